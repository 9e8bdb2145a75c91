"""`mapdream-server` (issue 5): not built yet; says so and exits non-zero."""

from __future__ import annotations

import argparse
import sys


def main(argv: list[str] | None = None) -> int:
    """Entry point of `mapdream-server`."""
    parser = argparse.ArgumentParser(
        prog="mapdream-server",
        description="Serve the MapDream step (POST /step and Zenoh). Not built yet: see issue 5.",
    )
    parser.parse_args(argv)
    print("mapdream-server: not built yet (issue 5: the inference service)", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())
