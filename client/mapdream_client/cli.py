"""`mapdream-client` (issue 5): not built yet; says so and exits non-zero."""

from __future__ import annotations

import argparse
import sys


def main(argv: list[str] | None = None) -> int:
    """Entry point of `mapdream-client`."""
    parser = argparse.ArgumentParser(
        prog="mapdream-client",
        description="Stream camera frames to a MapDream server and execute its action chunks. "
        "Not built yet: see issue 5.",
    )
    parser.parse_args(argv)
    print("mapdream-client: not built yet (issue 5: the robot client)", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())
