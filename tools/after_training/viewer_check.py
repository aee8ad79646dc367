"""The browser test of ``ns-viewer``: system Chromium, headless, on a poro-nerfacto run; one command.

    python tools/after_training/viewer_check.py --load-config outputs/mic/poro-nerfacto/main/config.yml \
        --screenshot docs/viewer_mic.jpg

or, for the viewer of a run while it trains (``ns-train poro-nerfacto --vis viewer`` on the bundled scene)::

    python tools/after_training/viewer_check.py --train 3000 --screenshot docs/viewer_mic_training.jpg

What it does, and what it checks (each failure exits non-zero, naming the check):

1. Starts ``ns-viewer --load-config CFG``, or ``ns-train poro-nerfacto --vis viewer --max-num-iterations STEPS``
   (through ``timed_viewer.py``: nerfstudio's entry points plus a frame log; the browser is put on the first eval
   camera) and waits for its page (HTTP 200). A training run opens the browser once training has passed
   ``--open-at-step`` (its occupancy grid pruned: at step 0 every cell is occupied and a frame costs many times
   what it costs later), reports its steps per second before and while the browser is connected, and must still
   be training when the checks end (the run quits when training completes, ``--viewer.quit-on-train-completion``).
2. Starts ``chromium --headless`` with WebGL on SwiftShader (the CPU) and a DevTools port, and drives it over the
   DevTools protocol with ``websocket-client`` (a nerfstudio dependency): nothing is downloaded.
3. Waits for the viewer's full-resolution (``high``) frame and screenshots the page. The viewport (the canvas) must
   show the scene: its central square (the eval camera's vertical field of view; the viewer pads the sides) is
   compared with the eval photo and with the frame the server sent. A blank or grey canvas fails both.
4. Opens the viewer's "Output type" dropdown in the page and reads its options: ``depth``, ``accumulation`` and
   ``samples_per_ray`` must be there; picks ``depth`` and checks that the canvas changes to a depth map.
5. Drags the camera for ``--drag-seconds`` and reports the preview (``low_move``) frames: resolution, model time and
   frame rate; then the ``high`` frame's time.

Prints a Markdown summary (and writes it to ``--summary`` if given). Run it under the CPU lock: it renders.
"""

from __future__ import annotations

import argparse
import base64
import io
import json
import os
import re
import shutil
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

import numpy as np
import websocket
from PIL import Image

HERE = Path(__file__).resolve().parent
REQUIRED_OUTPUTS = ("depth", "accumulation", "samples_per_ray")
DRAG_EVENT_S = 0.03
"""Pause between the drag's mouse events: ``--drag-seconds / DRAG_EVENT_S`` events on a fixed path. Each event's
DevTools round trip adds to the pause: the default 500 events took 35-41 s on 2 cores."""


STEP_LINE = re.compile(r"^\s*(\d+) \(\s*[\d.]+%\)", re.M)
"""nerfstudio's progress line while it trains: ``<step> (<percent>%)  <iteration time> ...``."""


def training_step(log: Path) -> int:
    """The last training step ns-train printed in ``log`` (-1 before the first)."""
    text = log.read_text(errors="replace") if log.exists() else ""
    return max((int(m) for m in STEP_LINE.findall(text)), default=-1)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def run_root(config_path: Path) -> Path:
    """The folder ns-train ran in: ns-viewer reads the checkpoints at the config's ``output_dir`` relative to its
    working directory, so a run trained with a relative ``--output-dir`` is viewed from there (else from here)."""
    import yaml  # nerfstudio's loader: the config is a pickled-style YAML of its dataclasses

    config = yaml.load(config_path.read_text(), Loader=yaml.Loader)
    base = Path(config.output_dir) / config.experiment_name / config.method_name / config.timestamp
    run_dir = Path(os.path.abspath(config_path)).parent  # "..": normalised; symlinks: kept, as the user named them
    if base.is_absolute() or run_dir.parts[-len(base.parts):] != base.parts:
        return Path.cwd()
    return Path(*run_dir.parts[: -len(base.parts)])


def server_log_tail(work: Path, lines: int = 15) -> str:
    text = (work / "viewer.log").read_text(errors="replace") if (work / "viewer.log").exists() else ""
    return "\n".join(text.splitlines()[-lines:])


def check_server(server: subprocess.Popen, work: Path) -> None:
    """Fail now, with the server's last lines, if it has exited: nothing it was waited for can come."""
    if server.poll() is not None:
        raise SystemExit(f"FAIL: the server exited ({server.returncode}); the end of its log:\n{server_log_tail(work)}")


def wait_http(url: str, timeout: float, server: subprocess.Popen, work: Path) -> float:
    t0 = time.time()
    while time.time() - t0 < timeout:
        try:
            with urllib.request.urlopen(url, timeout=2) as r:
                if r.status == 200:
                    return time.time() - t0
        except OSError:
            pass
        check_server(server, work)
        time.sleep(0.5)
    raise SystemExit(f"FAIL: {url} did not answer 200 within {timeout} s")


class DevTools:
    """A minimal Chrome DevTools protocol client: one page, blocking calls."""

    def __init__(self, port: int, timeout: float = 60):
        t0 = time.time()
        while True:
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=2) as r:
                    pages = [t for t in json.load(r) if t["type"] == "page"]
                if pages:
                    break
            except OSError:
                pass
            if time.time() - t0 > timeout:
                raise SystemExit("FAIL: chromium's DevTools port did not open")
            time.sleep(0.5)
        self.ws = websocket.create_connection(pages[0]["webSocketDebuggerUrl"], timeout=120, suppress_origin=True)
        self.next_id = 0

    def call(self, method: str, **params):
        self.next_id += 1
        self.ws.send(json.dumps({"id": self.next_id, "method": method, "params": params}))
        while True:
            msg = json.loads(self.ws.recv())
            if msg.get("id") == self.next_id:
                if "error" in msg:
                    raise RuntimeError(f"{method}: {msg['error']}")
                return msg["result"]

    def js(self, expression: str):
        result = self.call("Runtime.evaluate", expression=expression, returnByValue=True, awaitPromise=True)
        if "exceptionDetails" in result:
            raise RuntimeError(f"page script failed: {result['exceptionDetails']}")
        return result["result"].get("value")

    def screenshot(self) -> Image.Image:
        data = self.call("Page.captureScreenshot", format="png")["data"]
        return Image.open(io.BytesIO(base64.b64decode(data))).convert("RGB")


def read_frames(log: Path) -> list[dict]:
    if not log.exists():
        return []
    return [json.loads(line) for line in log.read_text().splitlines() if line.strip()]


def wait_frame(log: Path, predicate, timeout: float, server: subprocess.Popen, after: int = 0) -> dict:
    t0 = time.time()
    while time.time() - t0 < timeout:
        for frame in read_frames(log)[after:]:
            if "state" in frame and predicate(frame):
                return frame
        check_server(server, log.parent)  # after the scan: a frame logged just before the server exited counts
        time.sleep(0.25)
    raise SystemExit(f"FAIL: no matching viewer frame within {timeout} s (frames so far: {len(read_frames(log))})")


def psnr(a: np.ndarray, b: np.ndarray, mask: np.ndarray | None = None) -> float:
    err = (a - b) ** 2
    mse = err[mask].mean() if mask is not None else err.mean()
    return float(10 * np.log10(1.0 / max(mse, 1e-10)))


def centre_square(img: np.ndarray, size: int) -> np.ndarray:
    """The central ``h x h`` square of an ``[h, w, 3]`` image (w >= h), resized to ``size x size``, in [0, 1]."""
    h, w = img.shape[:2]
    x0 = (w - h) // 2
    crop = Image.fromarray((np.clip(img, 0, 1) * 255).astype(np.uint8)[:, x0 : x0 + h])
    return np.asarray(crop.resize((size, size), Image.LANCZOS), dtype=np.float32) / 255


CANVAS_RECT = """(() => {
  const cs = [...document.querySelectorAll('canvas')].map(c => c.getBoundingClientRect())
    .filter(r => r.width > 0).sort((a, b) => b.width * b.height - a.width * a.height);
  return cs.length ? {x: cs[0].x, y: cs[0].y, w: cs[0].width, h: cs[0].height} : null; })()"""

# Mantine's Select (viser's dropdown) is a read-only input showing the current value; its options are rendered
# (role=option) only while it is open.
OPEN_DROPDOWN = """(async () => {
  const inputs = [...document.querySelectorAll('input')].filter(e => e.value === %s);
  if (!inputs.length) return null;
  inputs[0].scrollIntoView(); inputs[0].click();
  await new Promise(r => setTimeout(r, 1000));
  const list = document.getElementById(inputs[0].getAttribute('aria-controls')) || document;
  return [...list.querySelectorAll('[role=option]')].map(o => o.textContent.trim()); })()"""

# Viser's slider has a number box beside it: focus it and select its text, then type into it (Input.insertText).
FOCUS_NUMBER = """(() => {
  const i = [...document.querySelectorAll('input')].find(e => e.value === %s);
  if (!i) return false;
  i.focus(); i.select(); return true; })()"""

PICK_OPTION = """(async () => {
  const o = [...document.querySelectorAll('[role=option]')].find(o => o.textContent.trim() === %s);
  if (!o) return false;
  for (const t of ['pointerdown', 'mousedown', 'pointerup', 'mouseup', 'click'])
    o.dispatchEvent(new MouseEvent(t, {bubbles: true}));
  return true; })()"""


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--load-config", type=Path, help="a finished run's config.yml: test ns-viewer on it")
    source.add_argument("--train", type=int, metavar="STEPS",
                        help="train poro-nerfacto on the bundled scene with --vis viewer for STEPS steps and test the "
                             "viewer while it trains")  # fmt: skip
    parser.add_argument("--open-at-step", type=int, default=300,
                        help="--train: open the browser once training has printed this step")  # fmt: skip
    parser.add_argument("--screenshot", type=Path, required=True, help="where the RGB screenshot goes (.jpg/.png)")
    parser.add_argument("--depth-screenshot", type=Path, help="also save the page with the depth output")
    parser.add_argument("--summary", type=Path, help="write the Markdown summary here too")
    parser.add_argument("--window", default="1200,800", help="browser window size, W,H")
    parser.add_argument("--drag-seconds", type=float, default=15.0,
                        help="length of the drag, as a number of mouse events: this over DRAG_EVENT_S")
    parser.add_argument("--chromium", default=shutil.which("chromium") or shutil.which("chromium-browser"))
    args = parser.parse_args()
    if not args.chromium:
        raise SystemExit("FAIL: no chromium on PATH (Debian: apt-get install chromium); pass --chromium")
    if args.load_config is not None and not args.load_config.is_file():
        raise SystemExit(f"FAIL: --load-config {args.load_config} is not a file (a run's config.yml)")

    work = Path(tempfile.mkdtemp(prefix="viewer_check_"))
    log = work / "frames.jsonl"
    port, devtools_port = free_port(), free_port()
    env = dict(os.environ, VIEWER_FRAME_LOG=str(log), PYTHONUNBUFFERED="1")  # unbuffered: the step lines as printed
    t_start = time.time()
    if args.train is None:
        what = "ns-viewer"
        command = ["--load-config", str(args.load_config.resolve())]
    else:
        what = "ns-train --vis viewer"
        command = ["train", "poro-nerfacto", "--vis", "viewer", "--max-num-iterations", str(args.train),
                   "--min-num-iterations", str(args.train),
                   "--output-dir", str(work / "outputs"), "--experiment-name", "mic", "--timestamp", "run"]  # fmt: skip
    server = subprocess.Popen(
        [sys.executable, str(HERE / "timed_viewer.py"), *command, "--viewer.websocket-port", str(port)],
        env=env, stdout=open(work / "viewer.log", "w"), stderr=subprocess.STDOUT, start_new_session=True,
        cwd=run_root(args.load_config) if args.load_config is not None else None,
    )  # fmt: skip
    browser = None
    lines = []
    try:
        wait_http(f"http://127.0.0.1:{port}/", 180, server, work)
        lines.append(f"- {what} served its page (HTTP 200) {time.time() - t_start:.0f} s after it started")
        if args.train is not None:
            while training_step(work / "viewer.log") < args.open_at_step:
                if server.poll() is not None or time.time() - t_start > 1800:
                    raise SystemExit(f"FAIL: training did not reach step {args.open_at_step} (exit {server.poll()})")
                time.sleep(1)
            t_open, step_open = time.time(), training_step(work / "viewer.log")
            lines.append(f"- training reached step {step_open} {t_open - t_start:.0f} s after start, no browser "
                         f"connected: {step_open / (t_open - t_start):.2f} steps/s (start-up included); the browser "
                         "opens now")  # fmt: skip
        browser = subprocess.Popen(
            [args.chromium, "--headless=new", "--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
             "--ignore-gpu-blocklist", "--remote-allow-origins=*", f"--window-size={args.window}", f"--remote-debugging-port={devtools_port}",
             f"--user-data-dir={work / 'chromium'}", "--no-first-run", "about:blank"],
            stdout=open(work / "chromium.log", "w"), stderr=subprocess.STDOUT, start_new_session=True,
        )  # fmt: skip
        dt = DevTools(devtools_port)
        dt.call("Page.enable")
        dt.call("Page.navigate", url=f"http://127.0.0.1:{port}/")
        webgl = dt.js("!!document.createElement('canvas').getContext('webgl2')")
        if not webgl:
            raise SystemExit("FAIL: no WebGL2 in headless chromium (SwiftShader flags ignored?)")

        # 3. the resting frame, compared with the photo and with what the server sent
        high = wait_frame(log, lambda f: f["state"] == "high" and f["output"] == "rgb", 300, server)
        time.sleep(3)  # the JPEG's trip to the page and its upload to WebGL
        camera = next(r for r in read_frames(log) if "camera_image" in r)
        shot = dt.screenshot()
        rect = dt.js(CANVAS_RECT)
        if rect is None:
            raise SystemExit("FAIL: the page has no canvas")
        # The control panel covers the canvas's right side; the viewport is the part left of it, whose aspect the
        # viewer matches (it pads its frame to the browser camera's aspect): width = height * frame aspect.
        width = min(rect["w"], rect["h"] * high["width"] / high["height"])
        box = tuple(round(v) for v in (rect["x"], rect["y"], rect["x"] + width, rect["y"] + rect["h"]))
        canvas = np.asarray(shot.crop(box), dtype=np.float32) / 255
        photo = Image.open(camera["camera_image"]).convert("RGBA")
        rgba = np.asarray(photo, dtype=np.float32) / 255
        alpha = rgba[..., 3:]
        photo_rgb = rgba[..., :3] * alpha + (1 - alpha)  # on white, as poro-nerfacto renders bounded scenes
        size = photo.size[1]
        seen = centre_square(canvas, size)
        sent = centre_square(np.load(work / "last_high_rgb.npy"), size)
        mask = alpha[..., 0] > 0.5
        checks = {
            "canvas vs photo, PSNR on the object (alpha > 0.5)": psnr(seen, photo_rgb, mask),
            "canvas vs photo, PSNR on the whole view": psnr(seen, photo_rgb),
            "canvas vs the frame the server sent, PSNR": psnr(seen, sent),
            "a blank white canvas vs photo, PSNR on the object (for scale)": psnr(np.ones_like(seen), photo_rgb, mask),
        }
        lines.append(f"- browser window {args.window}, canvas {box[2] - box[0]}x{box[3] - box[1]} px; "
                     f"resting frame at the eval camera {high['width']}x{high['height']} px, model time "
                     f"{high['render_s']:.2f} s")  # fmt: skip
        lines += [f"- {k}: {v:.2f} dB" for k, v in checks.items()]
        shot.save(args.screenshot, quality=85) if args.screenshot.suffix.lower() in (".jpg", ".jpeg") else shot.save(
            args.screenshot, optimize=True
        )
        # 15 dB on the object: a blank canvas scores ~4 dB there (the "for scale" line), the README's run ~22 dB
        # (the model, then JPEG at quality 90, the browser's upscaling to the viewport and the crop's +-1 px).
        failures = []
        if checks["canvas vs photo, PSNR on the object (alpha > 0.5)"] < 15:
            failures.append("the canvas does not show the scene (object PSNR vs the photo < 15 dB)")
        if checks["canvas vs the frame the server sent, PSNR"] < 20:
            failures.append("the canvas is not the frame the viewer rendered (PSNR < 20 dB)")

        # 4. the output dropdown
        options = dt.js(OPEN_DROPDOWN % json.dumps("rgb"))
        lines.append(f"- Output type options: {options}")
        missing = [o for o in REQUIRED_OUTPUTS if not options or o not in options]
        if missing:
            failures.append(f"the Output type dropdown lacks {missing}")
        else:
            n = len(read_frames(log))
            if not dt.js(PICK_OPTION % json.dumps("depth")):
                failures.append("could not pick 'depth' in the dropdown")
            else:
                depth_frame = wait_frame(log, lambda f: f["output"] == "depth" and f["state"] == "high", 120, server,
                                         after=n)
                time.sleep(3)
                depth_shot = dt.screenshot()
                depth_canvas = np.asarray(depth_shot.crop(box), dtype=np.float32) / 255
                diff = float(np.abs(centre_square(depth_canvas, size) - seen)[mask].mean())
                lines.append(f"- depth picked: server rendered 'depth' ({depth_frame['width']}x"
                             f"{depth_frame['height']}); mean change of the object's pixels {diff:.3f}")  # fmt: skip
                if diff < 0.05:
                    failures.append("picking 'depth' did not change the canvas")
                if args.depth_screenshot:
                    depth_shot.save(args.depth_screenshot, quality=85)
            dt.js(OPEN_DROPDOWN % json.dumps("depth"))
            dt.js(PICK_OPTION % json.dumps("rgb"))

        # 5. the preview while the camera moves
        n = len(read_frames(log))
        cx, cy = (box[0] + box[2]) / 2, (box[1] + box[3]) / 2
        dt.call("Input.dispatchMouseEvent", type="mousePressed", x=cx, y=cy, button="left", clickCount=1)
        t0 = time.time()
        for step in range(1, round(args.drag_seconds / DRAG_EVENT_S) + 1):  # a fixed path: runs can be compared
            dt.call("Input.dispatchMouseEvent", type="mouseMoved", x=cx + 150 * np.sin(step / 20), y=cy, button="left",
                    buttons=1)  # fmt: skip
            time.sleep(DRAG_EVENT_S)
        dt.call("Input.dispatchMouseEvent", type="mouseReleased", x=cx, y=cy, button="left", clickCount=1)
        drag = time.time() - t0
        final = wait_frame(log, lambda f: f["state"] == "high", 120, server, after=n)
        moving = [f for f in read_frames(log)[n:] if f.get("state") == "low_move"]
        if not moving:
            failures.append("dragging the canvas rendered no preview frames")
        else:
            res = statistics.mode(f"{f['width']}x{f['height']}" for f in moving)
            lines.append(
                f"- preview while dragging ({drag:.0f} s): {len(moving)} frames, {len(moving) / drag:.1f} frames/s; "
                f"resolution {res} (most frames; range {min(f['height'] for f in moving)}-"
                f"{max(f['height'] for f in moving)} px high); model time per frame median "
                f"{statistics.median(f['render_s'] for f in moving) * 1000:.0f} ms, colour map + JPEG "
                f"{statistics.median(f['send_s'] for f in moving) * 1000:.0f} ms; "
                f"{sum(f['width'] * f['height'] for f in moving) / sum(f['render_s'] for f in moving):,.0f} rays/s "
                "over the drag (its pixels over its model time)"
            )
        lines.append(f"- resting frame after the drag: {final['width']}x{final['height']}, model time "
                     f"{final['render_s']:.2f} s (the drag turned the camera: another view than the eval camera's)")

        # the resting frame at a 200 px "Max res"
        n = len(read_frames(log))
        if dt.js(FOCUS_NUMBER % json.dumps(str(max(final["width"], final["height"])))):
            dt.call("Input.insertText", text="200")
            for kind in ("keyDown", "keyUp"):
                dt.call("Input.dispatchKeyEvent", type=kind, key="Enter", code="Enter", windowsVirtualKeyCode=13)
            dt.js("document.activeElement.blur()")
            try:
                small = wait_frame(log, lambda f: f["state"] == "high" and max(f["width"], f["height"]) < 512, 60,
                                   server, after=n)  # fmt: skip
                lines.append(f"- typed 200 into Max res: resting frame {small['width']}x{small['height']}, model time "
                             f"{small['render_s']:.2f} s")  # fmt: skip
            except SystemExit:
                lines.append("- typing 200 into Max res rendered no smaller frame (not a failure: the slider's box "
                             "did not take the typed value)")  # fmt: skip
        else:
            lines.append("- found no Max res box to type into")
        if args.train is not None:
            step_end, connected_s = training_step(work / "viewer.log"), time.time() - t_open
            lines.append(f"- while the browser was connected: training went from step {step_open} to {step_end} in "
                         f"{connected_s:.0f} s, {(step_end - step_open) / connected_s:.2f} "
                         "steps/s (the viewer renders under the training lock: frames and steps take turns)")  # fmt: skip
        if server.poll() is not None:
            failures.append(f"{what} exited ({server.returncode}) before the checks ended"
                            + (": pass more --train steps" if args.train is not None else ""))
        summary = "\n".join(lines)
        print(summary)
        if args.summary:
            args.summary.write_text(summary + "\n")
        if failures:
            raise SystemExit("FAIL: " + "; ".join(failures))
        print("PASS")
    finally:
        for proc in (browser, server):
            if proc is not None and proc.poll() is None:
                os.killpg(proc.pid, signal.SIGTERM)
                try:
                    proc.wait(10)
                except subprocess.TimeoutExpired:
                    os.killpg(proc.pid, signal.SIGKILL)
        print(f"logs in {work}")


if __name__ == "__main__":
    main()
