"""Writes examples/demo/ (the walk-through's floorplan and frames) from a
bundle's parity fixtures, so the demo is always a floor the bundle was
checked on and never one it was trained on.

    python -m floorloc_trainer.demo --fixtures ../models/sloft-tiny/fixtures --out ../examples/demo
"""
from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--fixtures", default="../models/sloft-tiny/fixtures")
    ap.add_argument("--out", default="../examples/demo")
    args = ap.parse_args(argv)
    src, out = Path(args.fixtures), Path(args.out)
    fx = json.loads((src / "fixtures.json").read_text())
    (out / "frames").mkdir(parents=True, exist_ok=True)
    for old in (out / "frames").glob("*.jpg"):
        old.unlink()
    shutil.copyfile(src / fx["floorplan"]["file"], out / "floorplan.png")
    fp = fx["floorplan"]
    meta = {"building_id": "demo", "floor_id": "1", "pixels_per_meter": fp["pixels_per_meter"],
            "width": fp["width"], "height": fp["height"],
            "source": f"{src} (synthetic test floor, seed {fp['floor_seed']})"}
    (out / "floorplan.json").write_text(json.dumps(meta, indent=2) + "\n")
    frames = []
    for f in fx["frames"]:
        shutil.copyfile(src / f["file"], out / "frames" / f["file"])
        frames.append({"file": f"frames/{f['file']}", **f["pose"]})
    poses = {"frame": "floorplan pixels: origin top-left, x right, y down; yaw in degrees, 0 = +x, "
                      "counter-clockwise as displayed",
             "frames": frames}
    (out / "poses.json").write_text(json.dumps(poses, indent=2) + "\n")
    print(f"wrote {out}: floorplan {fp['width']}x{fp['height']} px, {len(frames)} frames")


if __name__ == "__main__":
    main()
