"""Retake docs/viewer.png: a screenshot of rerun's web viewer showing a real ``torchhand demo --view`` recording.

Usage: python scripts/viewer_screenshot.py [--out docs/viewer.png] [--frames 12] [--wait 600] [--width 1600]
[--height 1000] [--recording DEMO.rrd] [--layout screenshot|recording]

Steps: ``torchhand demo --view --frames N --out TMPDIR`` (a real run, unless ``--recording`` names an existing
``.rrd``); rerun's web viewer serving that recording, bound to 127.0.0.1 only; the system chromium, headless, with
software WebGL (ANGLE on SwiftShader), driven by playwright; screenshots every few seconds until the viewer has
rendered (enough non-background pixels and two consecutive shots that agree), bounded by ``--wait``; the PNG written
atomically (a temporary file renamed into place). The viewer and the browser are always stopped, however it ends.

``--layout screenshot`` (the default) loads a blueprint made here (one hull fit's voxels, its Gaussians as
ellipsoids with its skeleton and the truth, the camera rig, the keypoint error and the 8 silhouettes); ``--layout
recording`` shows the layout that ``demo.rrd`` carries (what ``rerun demo.rrd`` opens).

Needs ``apt-get install -y chromium`` and ``pip install playwright`` (or ``pip install -e '.[view,screenshot]'``);
playwright drives /usr/bin/chromium and never downloads a browser. Not run by CI or the test suite: it needs
chromium and takes minutes on a CPU (software rendering). See docs/viewer.md.
"""

from __future__ import annotations

import argparse
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from urllib.parse import quote

ROOT = Path(__file__).resolve().parent.parent
GL_FLAGS = ["--use-gl=angle", "--use-angle=swiftshader", "--enable-unsafe-swiftshader"]
HOST = "127.0.0.1"
APP_ID = "torchhand"  # the application id of torchhand's recordings (torchhand.view.record)
POLL_S = 10.0


class ScreenshotError(RuntimeError):
    """A step failed; the message is one line for the user."""


def find_chromium(explicit: str | None) -> str:
    """The chromium executable: ``explicit``, else ``chromium`` / ``chromium-browser`` on PATH."""
    for cand in [explicit] if explicit else ["chromium", "chromium-browser", "/usr/bin/chromium"]:
        path = shutil.which(cand)
        if path:
            return path
    raise ScreenshotError(
        f"chromium not found ({explicit or 'chromium on PATH'}): install it with "
        "`apt-get update && apt-get install -y chromium` (or pass --chromium PATH)"
    )


def import_playwright():
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        raise ScreenshotError(
            "playwright is not installed: `.venv/bin/pip install playwright` (or `pip install -e '.[screenshot]'`); "
            "it drives the system chromium, no `playwright install` needed"
        ) from None
    return sync_playwright


def find_rerun() -> list[str]:
    """The rerun viewer binary itself (the ``rerun`` console script is a wrapper that would outlive a kill)."""
    try:
        import rerun_cli
    except ImportError:
        raise ScreenshotError("rerun is not installed: `.venv/bin/pip install -e '.[view]'` (rerun-sdk)") from None
    binary = Path(rerun_cli.__file__).parent / "rerun"
    if binary.is_file():
        return [str(binary)]
    return [sys.executable, "-m", "rerun_cli"]


def free_port() -> int:
    with socket.socket() as s:
        s.bind((HOST, 0))
        return s.getsockname()[1]


def stop(proc: subprocess.Popen | None, name: str) -> None:
    """Terminate ``proc``'s process group (it was started in its own session), then kill it after 10 s."""
    if proc is None or proc.poll() is not None:
        return
    for sig, grace in ((signal.SIGTERM, 10), (signal.SIGKILL, 5)):
        try:
            os.killpg(proc.pid, sig)
        except ProcessLookupError:
            return
        try:
            proc.wait(grace)
            return
        except subprocess.TimeoutExpired:
            continue
    print(f"warning: {name} (pid {proc.pid}) did not exit", file=sys.stderr)


def run_demo(frames: int, out: Path) -> Path:
    cmd = [sys.executable, "-m", "torchhand", "demo", "--view", "--frames", str(frames), "--out", str(out)]
    print("$", " ".join(cmd), flush=True)
    t0 = time.perf_counter()
    done = subprocess.run(cmd, cwd=ROOT)
    if done.returncode != 0:
        raise ScreenshotError(f"torchhand demo failed (exit {done.returncode})")
    rrd = out / "demo.rrd"
    if not rrd.is_file():
        raise ScreenshotError(f"torchhand demo wrote no {rrd}")
    print(f"demo: {time.perf_counter() - t0:.0f} s", flush=True)
    return rrd


def screenshot_blueprint(path: Path, num_cameras: int = 8) -> Path:
    """A blueprint for the screenshot: the exact M-step's fit of the 8-camera hull (its voxels coloured by the
    responsibilities with its skeleton; its Gaussians as ellipsoids with its keypoints and the true skeleton), the
    rig, the keypoint error of every fit and the silhouettes; no class labels over the 3D views."""
    import rerun as rr
    import rerun.blueprint as rrb

    quiet = [rr.Points3D.from_fields(show_labels=False), rr.Ellipsoids3D.from_fields(show_labels=False)]
    # the hand's fingers point along +y with the palm in the x-y plane: look at it from the front, a little from
    # the thumb's side and below
    eye = rrb.EyeControls3D(
        kind=rrb.Eye3DKind.Orbital, position=(0.10, -0.08, 0.24), look_target=(-0.01, 0.05, -0.005), eye_up=(0, 1, 0)
    )
    fit = "/world/hull_exact"
    top = rrb.Horizontal(
        rrb.Spatial3DView(
            origin="/world", contents=[f"{fit}/voxels", f"{fit}/skeleton"], name="hull voxels, exact fit",
            eye_controls=eye, defaults=quiet,
        ),
        rrb.Spatial3DView(
            origin="/world", contents=[f"{fit}/gaussians", f"{fit}/skeleton", f"{fit}/keypoints", "/world/truth/**"],
            name="ellipsoids, skeleton, truth", eye_controls=eye, defaults=quiet,
        ),
        rrb.Spatial3DView(
            origin="/world", contents=["/world/input/**", "/world/cameras/**"], name="rig", defaults=quiet
        ),
    )  # fmt: skip
    cams = [rrb.Spatial2DView(origin=f"/world/cameras/cam{c}/image", name=f"cam{c}") for c in range(num_cameras)]
    bottom = rrb.Horizontal(
        rrb.TimeSeriesView(origin="/metrics/keypoint_error_mm", name="keypoint error (mm)"),
        rrb.Grid(*cams, grid_columns=4),
        column_shares=[1, 2],
    )
    blueprint = rrb.Blueprint(
        rrb.Vertical(top, bottom, row_shares=[3, 2]),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(state="collapsed"),
    )
    blueprint.save(APP_ID, path)
    return path


def start_viewer(files: list[Path], log: Path) -> tuple[subprocess.Popen, str]:
    """rerun's web viewer on ``files``, listening on 127.0.0.1 only; returns the process and the page's URL."""
    web, grpc = free_port(), free_port()
    cmd = [*find_rerun(), *map(str, files), "--web-viewer", "--bind", HOST, "--web-viewer-port", str(web),
           "--port", str(grpc), "--hide-welcome-screen"]  # fmt: skip
    print("$", " ".join(cmd), flush=True)
    with open(log, "wb") as f:
        proc = subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                start_new_session=True)  # fmt: skip
    deadline = time.monotonic() + 60
    while True:
        if proc.poll() is not None:
            raise ScreenshotError(f"rerun exited ({proc.returncode}) before serving: see {log}")
        try:
            with socket.create_connection((HOST, web), timeout=1):
                break
        except OSError:
            if time.monotonic() > deadline:
                raise ScreenshotError(f"rerun's web viewer did not listen on {HOST}:{web} within 60 s") from None
            time.sleep(0.5)
    url = f"http://{HOST}:{web}/?url=" + quote(f"rerun+http://{HOST}:{grpc}/proxy", safe="")
    return proc, url


def content_fraction(png: bytes) -> float:
    """The share of pixels (top and bottom bars aside) that differ from the most common colour: about 0.02 for
    rerun's welcome or loading screen, 0.2 once the demo's panels are drawn."""
    import io

    import numpy as np
    from PIL import Image

    a = np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), dtype=np.int16)
    body = a[40:-40].reshape(-1, 3)
    colours, counts = np.unique(body, axis=0, return_counts=True)
    return float((np.abs(body - colours[counts.argmax()]).sum(-1) > 30).mean())


def changed_fraction(a: bytes, b: bytes) -> float:
    import io

    import numpy as np
    from PIL import Image

    x, y = (np.asarray(Image.open(io.BytesIO(p)).convert("RGB"), dtype=np.int16) for p in (a, b))
    return 1.0 if x.shape != y.shape else float((np.abs(x - y).sum(-1) > 30).mean())


def capture(url: str, chromium: str, width: int, height: int, wait: float, min_content: float) -> bytes:
    """Screenshots of ``url`` every POLL_S seconds until the viewer has drawn (the content fraction at least
    ``min_content`` and under 0.2 % of pixels changed since the last shot), at most ``wait`` seconds."""
    sync_playwright = import_playwright()
    t0 = time.monotonic()
    with sync_playwright() as pw:
        try:
            browser = pw.chromium.launch(executable_path=chromium, headless=True, args=[*GL_FLAGS, "--no-sandbox"])
        except Exception as e:  # playwright's Error: the first line says why
            raise ScreenshotError(f"{chromium} did not start: {str(e).strip().splitlines()[0]}") from None
        try:
            page = browser.new_page(viewport={"width": width, "height": height})
            page.goto(url, timeout=60_000)
            last, shot = None, None
            while True:
                time.sleep(POLL_S)
                shot = page.screenshot(timeout=120_000)
                elapsed = time.monotonic() - t0
                content = content_fraction(shot)
                change = 1.0 if last is None else changed_fraction(last, shot)
                print(f"  {elapsed:5.0f} s: {content:.1%} drawn, {change:.2%} changed", flush=True)
                if content >= min_content and change < 0.002:
                    return shot
                if elapsed > wait:
                    if content >= min_content:
                        print(f"warning: still changing after --wait {wait:.0f} s; keeping the last shot",
                              file=sys.stderr)  # fmt: skip
                        return shot
                    raise ScreenshotError(
                        f"the viewer drew only {content:.1%} of the page within --wait {wait:.0f} s "
                        "(still the loading screen?): raise --wait"
                    )
                last = shot
        finally:
            browser.close()


def write_atomic(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "viewer.png", help="the PNG to write")
    parser.add_argument("--frames", type=int, default=12, help="frames of the demo's wave (5 to 50)")
    parser.add_argument("--wait", type=float, default=600.0, help="most seconds to wait for the viewer to draw")
    parser.add_argument("--width", type=int, default=1600)
    parser.add_argument("--height", type=int, default=1000)
    parser.add_argument("--recording", type=Path, help="an existing demo.rrd to show instead of running the demo")
    parser.add_argument("--layout", choices=["screenshot", "recording"], default="screenshot",
                        help="the blueprint made here, or the recording's own layout")  # fmt: skip
    parser.add_argument("--chromium", help="the chromium executable (default: chromium on PATH)")
    parser.add_argument("--min-content", type=float, default=0.08, help="share of non-background pixels to accept")
    args = parser.parse_args(argv)
    t0 = time.perf_counter()
    viewer = None
    try:
        chromium = find_chromium(args.chromium)
        import_playwright()
        find_rerun()
        if not 5 <= args.frames <= 50:
            raise ScreenshotError(f"--frames must be between 5 and 50, got {args.frames}")
        with tempfile.TemporaryDirectory(prefix="viewer_screenshot_") as tmp:
            tmp = Path(tmp)
            rrd = args.recording if args.recording is not None else run_demo(args.frames, tmp / "demo")
            if not rrd.is_file():
                raise ScreenshotError(f"--recording: no file {rrd}")
            files = [rrd] if args.layout == "recording" else [rrd, screenshot_blueprint(tmp / "screenshot.rbl")]
            log = tmp / "rerun.log"
            try:
                viewer, url = start_viewer(files, log)
                print(f"viewer: {url}; chromium: {chromium}", flush=True)
                t1 = time.perf_counter()
                png = capture(url, chromium, args.width, args.height, args.wait, args.min_content)
                print(f"viewer drawn after {time.perf_counter() - t1:.0f} s", flush=True)
            finally:
                stop(viewer, "rerun")
            write_atomic(args.out, png)
    except ScreenshotError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"wrote {args.out} ({len(png) / 1e3:.0f} kB) in {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
