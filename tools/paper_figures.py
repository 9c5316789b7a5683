"""Copy an experiment's figures into the docs, small: `tools/paper_figures.py runs/exp-claims docs/paper/figures`.

Every PNG under the experiment folder (its own and its sub-experiments', not the runs') is written to
the destination as a 64-colour palette PNG, which keeps a line plot legible at a third of the size.
"""

from __future__ import annotations

import sys
from pathlib import Path

from PIL import Image

COLORS = 64


def copy_small(src: Path, dst: Path) -> list[Path]:
    dst.mkdir(parents=True, exist_ok=True)
    out = []
    for png in sorted(src.glob("*.png")) + sorted(src.glob("*/*.png")):
        if "runs" in png.relative_to(src).parts:
            continue
        target = dst / png.name
        Image.open(png).convert("RGB").quantize(COLORS).save(target, optimize=True)
        out.append(target)
    return out


def main(argv: list[str]) -> int:
    if len(argv) != 2:
        print(__doc__, file=sys.stderr)
        return 2
    written = copy_small(Path(argv[0]), Path(argv[1]))
    total = sum(p.stat().st_size for p in written)
    print(f"{len(written)} figures, {total / 1024:.0f} KiB, in {argv[1]}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
