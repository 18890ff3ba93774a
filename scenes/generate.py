"""Regenerate the example stages of this folder from code: ``python scenes/generate.py [FOLDER]``.

The generators live in ``pyramid_warp.scenes`` (the ``demo`` command uses the same code), so the
committed files are only a convenience for viewers and tests and are always reproducible.
"""

import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))  # run from a source checkout without installing

from pyramid_warp import scenes  # noqa: E402


def main(argv: list[str]) -> int:
    folder = Path(argv[0]) if argv else HERE
    for path in scenes.write_all(folder):
        print(f"{path} ({path.stat().st_size / 1024:.0f} KB)")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
