"""Cuts DejaVu Sans to the characters forcing's plots use, and moves each
glyph's bounding box to start at x = 0.

plotters' ab_glyph text drawing places a glyph's bitmap at the pen position,
dropping the glyph's left side bearing, which spaces letters unevenly. A
zero-length contour at x = 0 makes the bounding box (which ttf-parser computes
from the points) begin at the pen, so the ink lands where the font puts it.

    python3 prepare_font.py /usr/share/fonts/truetype/dejavu/DejaVuSans.ttf
"""

import sys

from fontTools import subset
from fontTools.ttLib import TTFont

UNICODES = (
    "U+0020-007E,U+00A0-00FF,U+0370-03FF,U+2010-2027,U+2030-2044,"
    "U+2070-209F,U+2190-2193,U+2212,U+2248,U+2264,U+2265,U+221A,U+221E"
)
OUT = "DejaVuSans-subset.ttf"


def main(source: str) -> None:
    options = subset.Options()
    options.hinting = False
    options.name_IDs = ["*"]
    font = TTFont(source)
    sub = subset.Subsetter(options)
    sub.populate(unicodes=subset.parse_unicodes(UNICODES))
    sub.subset(font)
    glyf = font["glyf"]
    moved = 0
    for name in font.getGlyphOrder():
        g = glyf[name]
        if g.isComposite() or g.numberOfContours <= 0:
            continue
        coords = g.getCoordinates(glyf)[0]
        if min(x for x, _ in coords) <= 0:
            continue
        y = min(y for _, y in coords)
        # One on-curve point, its own contour: no area, so nothing is drawn.
        g.coordinates.append((0, y))
        g.flags.append(1)
        g.endPtsOfContours.append(len(g.coordinates) - 1)
        g.numberOfContours += 1
        moved += 1
    font.save(OUT)
    print(
        f"{OUT}: {len(font.getGlyphOrder())} glyphs, {moved} bounding boxes moved to x = 0"
    )


if __name__ == "__main__":
    main(sys.argv[1])
