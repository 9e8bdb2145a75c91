"""MapDream core: the simulator, the model and the step pipeline shared by server and trainer."""

__version__ = "0.1.0"
