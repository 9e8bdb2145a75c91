"""`mapdream-trainer`: data, collection, SPT, evaluation, RFT and checkpoint pushes."""
