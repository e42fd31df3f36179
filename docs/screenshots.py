"""Render the Rerun viewer headless and save a PNG: look at the views before committing a change to them.

    python docs/screenshots.py recordings/run.mcap                 # -> recordings/run.png (via nodes.view)
    python docs/screenshots.py run.rrd --out /tmp/run.png --size 1600x900

Needs Xvfb and a Vulkan driver (on Debian: ``apt-get install -y xvfb
mesa-vulkan-drivers``; Mesa's llvmpipe renders on the CPU). It starts its
own Xvfb (with the Composite extension, which the viewer's window needs) on
a free display, runs ``rerun --screenshot-to`` with ``WGPU_BACKEND=vulkan``
on a free gRPC port, and stops both by PID. The viewer starts playing, so
the time cursor sits wherever playback is when the screenshot is taken, and
a hover tooltip may show in the 3D view (moving the X pointer away does not
remove it). On a loaded 2-core machine a screenshot takes 1-2 minutes.

Exit codes: 0 saved; 1 the viewer failed (its log is printed); 2 bad
command line or missing tool.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from nodes.run.supervise import free_port  # noqa: E402
from nodes.views.rerun_log import rerun_command  # noqa: E402

TIMEOUT_S = 300.0


def free_display() -> int:
    """An X display number with no lock file."""
    for number in range(90, 190):
        if not Path(f"/tmp/.X{number}-lock").exists() and not Path(f"/tmp/.X11-unix/X{number}").exists():
            return number
    raise RuntimeError("no free X display number in :90-:189")


def to_rrd(recording: Path, folder: Path) -> Path:
    """An .rrd of ``recording``: itself, or nodes.view's conversion of an MCAP file into ``folder``."""
    if recording.suffix == ".rrd":
        return recording
    rrd = folder / f"{recording.stem}.rrd"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    subprocess.run([sys.executable, "-m", "nodes.view", str(recording), "--save", str(rrd)], cwd=ROOT, env=env,
                   check=True, timeout=TIMEOUT_S, stdout=subprocess.DEVNULL)
    return rrd


def screenshot(rrd: Path, out: Path, size: str, log: Path) -> int:
    """The viewer's return code after it saved ``out`` (or failed), under a private Xvfb."""
    display = free_display()
    xvfb = subprocess.Popen(["Xvfb", f":{display}", "-screen", "0", f"{size}x24", "+extension", "Composite",
                             "-nolisten", "tcp"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 10
        while not Path(f"/tmp/.X11-unix/X{display}").exists():
            if xvfb.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"Xvfb :{display} did not start")
            time.sleep(0.1)
        env = dict(os.environ, DISPLAY=f":{display}", WGPU_BACKEND="vulkan", RERUN_ANALYTICS="false")
        env.pop("WAYLAND_DISPLAY", None)
        with log.open("w") as output:
            viewer = subprocess.run([rerun_command(), "--port", str(free_port()), "--window-size", size,
                                     "--hide-welcome-screen", "--screenshot-to", str(out), str(rrd)],
                                    env=env, stdout=output, stderr=subprocess.STDOUT, timeout=TIMEOUT_S)
        return viewer.returncode
    finally:
        xvfb.terminate()
        xvfb.wait(10)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python docs/screenshots.py", description=__doc__.split("\n\n")[0])
    parser.add_argument("recording", type=Path, metavar="FILE.mcap|FILE.rrd")
    parser.add_argument("--out", type=Path, metavar="OUT.png", help="default: FILE.png next to the recording")
    parser.add_argument("--size", default="1920x1080", help="window size in logical points (default: %(default)s)")
    args = parser.parse_args(argv)
    if not args.recording.exists():
        parser.error(f"{args.recording}: no such file")
    if shutil.which("Xvfb") is None:
        parser.error("Xvfb not found (apt-get install -y xvfb mesa-vulkan-drivers)")
    out = (args.out or args.recording.with_suffix(".png")).resolve()
    out.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as folder:
        log = Path(folder) / "viewer.log"
        code = screenshot(to_rrd(args.recording.resolve(), Path(folder)), out, args.size, log)
        if code != 0 or not out.exists():
            print(log.read_text(), file=sys.stderr)
            return 1
    print(out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
