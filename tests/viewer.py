"""Look at a recording as a user does: open it in a headless Rerun viewer (rerun-sdk's
ViewerClient on a software Vulkan driver: Debian's mesa-vulkan-drivers), screenshot each
visible panel at the given times, and measure how much of each panel is data.

    python -m tests.viewer FILE.rrd OUT_DIR [TIMELINE=VALUE ...]     # screenshots, prints a table

A panel's "ink" is the fraction of its pixels that are coloured (max - min channel > 60): the
viewer draws its own chrome (grid, axes, labels, "No data available.") in greys, and the data
in colour (series lines, meshes, images, tensors), so an empty panel has ink 0.0000 and one
with one thin line about 0.005. Text panels are all grey and are not measured.
"""
from __future__ import annotations

import os
import socket
import sys
import time
from pathlib import Path

INK_MIN = 0.002
VULKAN_ICDS = (Path("/usr/share/vulkan/icd.d"), Path("/etc/vulkan/icd.d"))


def why_no_viewer() -> str | None:
    """None when a headless viewer can run here, else why not."""
    exe = Path(sys.executable).parent / "rerun"
    if not exe.exists():
        return f"no rerun viewer at {exe}"
    if not any(p.is_dir() and any(p.glob("*.json")) for p in VULKAN_ICDS):
        return "no Vulkan driver for a headless viewer (apt-get install mesa-vulkan-drivers)"
    return None


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def ink(png: Path) -> float:
    import numpy as np
    from PIL import Image

    a = np.asarray(Image.open(png).convert("RGB")).astype(np.int16)
    return float(((a.max(axis=2) - a.min(axis=2)) > 60).mean())


def look(rrd: Path, out: Path, times: dict[str, int] | None = None, whole: bool = True) -> dict[tuple[str, str], float]:
    """Screenshots of `rrd` into `out` (the whole window as `{timeline}.png`, and each visible
    panel as `{timeline}__{panel}.png`) at each {timeline: value} of `times` (None: the
    recording as it opens, as "default"); returns {(timeline, panel name): ink} for every
    panel that is not text."""
    from rerun.experimental import ViewerClient

    out.mkdir(parents=True, exist_ok=True)
    exe = Path(sys.executable).parent / "rerun"
    viewer = ViewerClient.spawn(headless=True, port=_free_port(), hide_welcome_screen=True, executable_path=str(exe))
    found: dict[tuple[str, str], float] = {}
    try:
        viewer.open(str(Path(rrd).resolve()))
        for _ in range(120):              # until the file has loaded
            time.sleep(0.5)
            if not getattr(viewer.get_state(), "loading", None):
                break
        time.sleep(float(os.environ.get("RERUN_SCREENSHOT_WAIT", "3")))
        for timeline, value in (times or {"default": None}).items():
            if value is not None:
                viewer.set_time(timeline, sequence=int(value), play_state="paused")
                time.sleep(3)
            if whole:
                viewer.save_screenshot(str(out / f"{timeline}.png"))
            for view in viewer.get_state().views:
                if not view.visible or view.view_class == "TextDocument":
                    continue
                safe = "".join(c if c.isalnum() else "_" for c in view.name)
                png = out / f"{timeline}__{safe}.png"
                try:
                    viewer.save_screenshot(str(png), view_id=view.view_id)
                except ConnectionError:       # a panel on a tab that is not open
                    continue
                found[(timeline, view.name)] = ink(png)
    finally:
        viewer.quit()
    return found


def main() -> None:
    if len(sys.argv) < 3:
        sys.exit(__doc__)
    times = dict((t.split("=")[0], int(t.split("=")[1])) for t in sys.argv[3:]) or None
    for (timeline, name), value in sorted(look(Path(sys.argv[1]), Path(sys.argv[2]), times).items()):
        print(f"{timeline:16s} {name:32s} ink {value:.4f}{'  EMPTY' if value < INK_MIN else ''}")


if __name__ == "__main__":
    main()
