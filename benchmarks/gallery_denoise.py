"""The demo's gallery as rendered | denoised, side by side, with each picture's times.

    pbrfit demo --out demo                      # renders the gallery (raw pictures kept in demo/images/raw/)
    python benchmarks/gallery_denoise.py demo   # -> docs/results/gallery_denoise.png and .json

The montage shows the pictures where the grain was worst (``CLOSE_UPS``), as rendered and denoised,
as 1:1 crops of their centre (grain disappears when a picture is shrunk), in true colour; the JSON
lists render and denoise seconds for every picture of the gallery, and the totals.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

ROOT = Path(__file__).resolve().parents[1]
TILE = 112
LABEL = 14
#: The gallery's pictures shown as close-ups: the glTF-PBR spheres and the glTF models under the sky's sun.
CLOSE_UPS = ("glTF metallic-roughness spheres (level 2)", "PBR spheres in the lake", "Duck, its own PBR materials",
             "WaterBottle, its own PBR materials", "Emission (level 1)", "Mirror sphere in the lake")


def _tile(path: Path) -> Image.Image:
    """The centre of the picture at 1:1 (a TILE x TILE crop)."""
    image = Image.open(path).convert("RGB")
    left, top = (image.width - TILE) // 2, (image.height - TILE) // 2
    return image.crop((left, top, left + TILE, top + TILE))


def montage(demo: Path, entries: list[dict], columns: int = 3) -> Image.Image:
    """Pairs (as rendered | denoised), ``columns`` pairs per row, each under its title and times."""
    pairs = [e for e in entries if e.get("raw_image") and e["title"] in CLOSE_UPS]
    rows = -(-len(pairs) // columns)
    width, height = columns * (2 * TILE + 8), rows * (TILE + LABEL + 6)
    sheet = Image.new("RGB", (width, height), "white")
    draw = ImageDraw.Draw(sheet)
    for i, entry in enumerate(pairs):
        x, y = (i % columns) * (2 * TILE + 8), (i // columns) * (TILE + LABEL + 6)
        sheet.paste(_tile(demo / entry["raw_image"]), (x, y + LABEL))
        sheet.paste(_tile(demo / entry["image"]), (x + TILE, y + LABEL))
        title = f"{entry['title'][:24]}: {entry['render_seconds']} + {entry['denoise_seconds']} s"
        draw.text((x + 2, y + 1), title, fill="black")
    return sheet


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("demo", type=Path, help="a folder written by `pbrfit demo`")
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "results" / "gallery_denoise.png")
    args = parser.parse_args(argv)
    record = json.loads((args.demo / "gallery.json").read_text())
    entries = [e for e in record if "preset" in e]
    sheet = montage(args.demo, entries)
    sheet.save(args.out, optimize=True)
    figures = {"pictures": [{k: e.get(k) for k in ("title", "preset", "seconds", "render_seconds", "denoise_seconds")}
                            for e in entries],
               "denoised": sum(1 for e in entries if e.get("denoise_seconds") is not None),
               "render_seconds": round(sum(e.get("render_seconds") or 0 for e in entries), 1),
               "denoise_seconds": round(sum(e.get("denoise_seconds") or 0 for e in entries), 1),
               "fit_seconds": next((e.get("seconds") for e in record if "preset" not in e), None)}
    args.out.with_suffix(".json").write_text(json.dumps(figures, indent=2))
    print(f"wrote {args.out} ({args.out.stat().st_size // 1024} KB); {figures['denoised']} pictures denoised, "
          f"render {figures['render_seconds']} s, denoise {figures['denoise_seconds']} s in all")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
