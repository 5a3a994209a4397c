"""Screenshots of a run's TensorBoard views in headless Chromium (the images of docs/tensorboard.md).

    python experiments/tensorboard_screenshots.py RUN_DIR [--out docs] [--wait 60]

``RUN_DIR`` is a run directory of ``mann-torch run`` (its ``tensorboard/`` folder is served); the
images of docs/ come from scenario 1 with three controllers:

    mann-torch run configs/scenario1.yaml --out runs \\
        --set "controllers={nn: {memory: 'off', label: NN}, mann: {memory: dynamic, label: MANN}, \\
               mann_cw0: {memory: dynamic, c_w: 0, label: 'MANN-w (c_w = 0)'}}"

It starts a TensorBoard server on 127.0.0.1 and Chromium (Debian's ``chromium``: ``apt-get install
chromium``) headless with a fresh profile, drives it over the DevTools protocol (``aiohttp``, which
the ``[ray]`` extra installs), unticks *Ignore outliers in chart scaling* as the README asks a reader
to, and writes ``tensorboard_tracking_view.png`` (Custom Scalars, top), ``tensorboard_memory_view.png``
(the memory of NN 1, whole run and zoomed on the changes) and ``tensorboard_hparams.png``. Both
processes are stopped by their own process ids. ``--wait`` is the seconds given to the charts to
load after each step (a loaded machine needs more).
"""

from __future__ import annotations

import argparse
import asyncio
import base64
import json
import shutil
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

CHROMIUM_FLAGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--hide-scrollbars",
]

#: JavaScript: the paper-checkboxes whose text holds a label, through every shadow root.
FIND_CHECKBOXES = """(function(text){ const out = []; const walk = (root) => {
  for (const el of root.querySelectorAll('*')) {
    if (el.tagName === 'PAPER-CHECKBOX' && el.textContent.includes(text)) out.push(el);
    if (el.shadowRoot) walk(el.shadowRoot); } }; walk(document); return out; })"""
#: JavaScript: scroll the first element whose own text holds a string to the top of the view.
SCROLL_TO = """(function(text){ let hit = null; const walk = (root) => {
  for (const el of root.querySelectorAll('*')) {
    if (!hit) for (const n of el.childNodes) if (n.nodeType === 3 && n.textContent.includes(text)) hit = el;
    if (el.shadowRoot) walk(el.shadowRoot); } }; walk(document);
  if (hit) { hit.scrollIntoView(); } return !!hit; })"""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _answers(url: str) -> bool:
    try:
        with urllib.request.urlopen(url, timeout=5):
            return True
    except OSError:
        return False


def _wait_http(url: str, seconds: float) -> None:
    deadline = time.monotonic() + seconds
    while not _answers(url):
        if time.monotonic() > deadline:
            raise SystemExit(f"no answer from {url} within {seconds:g} s")
        time.sleep(0.3)


class _Page:
    """One Chromium tab over the DevTools protocol."""

    def __init__(self, ws):
        self.ws, self.n = ws, 0

    async def cmd(self, method: str, **params):
        self.n += 1
        me = self.n
        await self.ws.send_str(json.dumps({"id": me, "method": method, "params": params}))
        async for msg in self.ws:
            d = json.loads(msg.data)
            if d.get("id") == me:
                if "error" in d:
                    raise RuntimeError(f"{method}: {d['error']}")
                return d.get("result", {})
        raise RuntimeError(f"{method}: the browser closed the connection")

    async def js(self, expression: str):
        return (await self.cmd("Runtime.evaluate", expression=expression, returnByValue=True))["result"].get(
            "value"
        )

    async def shot(self, path: Path) -> None:
        data = (await self.cmd("Page.captureScreenshot", format="png"))["data"]
        path.write_bytes(base64.b64decode(data))
        print(f"wrote {path}")


async def _screenshots(cdp_port: int, base: str, out: Path, wait: float) -> None:
    import aiohttp

    async with aiohttp.ClientSession() as http:
        async with http.get(f"http://127.0.0.1:{cdp_port}/json") as r:
            target = next(t for t in await r.json() if t["type"] == "page")
        async with http.ws_connect(target["webSocketDebuggerUrl"], max_msg_size=0) as ws:
            page = _Page(ws)
            await page.cmd(
                "Emulation.setDeviceMetricsOverride",
                width=1600,
                height=1500,
                deviceScaleFactor=1,
                mobile=False,
            )
            await page.cmd("Page.navigate", url=f"{base}/#custom_scalars&_smoothingWeight=0")
            await asyncio.sleep(wait)
            await page.js(FIND_CHECKBOXES + "('Ignore outliers').map(c => { if (c.checked) c.click(); })")
            await asyncio.sleep(wait)
            await page.shot(out / "tensorboard_tracking_view.png")
            await page.cmd(
                "Emulation.setDeviceMetricsOverride",
                width=1600,
                height=2300,
                deviceScaleFactor=1,
                mobile=False,
            )
            if not await page.js(SCROLL_TO + "('memory of NN 1 (computes x_2,d), mann (runs')"):
                raise SystemExit("no memory category of NN 1 of a controller 'mann' in this run")
            await asyncio.sleep(wait)
            await page.shot(out / "tensorboard_memory_view.png")
            await page.cmd(
                "Emulation.setDeviceMetricsOverride",
                width=1600,
                height=700,
                deviceScaleFactor=1,
                mobile=False,
            )
            await page.cmd("Page.navigate", url=f"{base}/#hparams")
            await asyncio.sleep(wait / 2)
            await page.shot(out / "tensorboard_hparams.png")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run_dir", type=Path)
    ap.add_argument("--out", type=Path, default=Path("docs"))
    ap.add_argument("--wait", type=float, default=60.0)
    args = ap.parse_args(argv)
    logdir = args.run_dir / "tensorboard"
    if not logdir.is_dir():
        ap.error(f"run_dir: {str(args.run_dir)!r} holds no tensorboard/ folder")
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    tensorboard = Path(sys.executable).with_name("tensorboard")
    if chromium is None:
        ap.error("chromium is not installed (Debian: apt-get install chromium)")
    try:
        import aiohttp  # noqa: F401
    except ImportError:
        ap.error("aiohttp is not installed: pip install aiohttp (or the [ray] extra)")
    args.out.mkdir(parents=True, exist_ok=True)
    tb_port, cdp_port = _free_port(), _free_port()
    profile = tempfile.mkdtemp(prefix="mann-torch-chromium-")
    tb = subprocess.Popen(
        [
            str(tensorboard) if tensorboard.exists() else "tensorboard",
            "--logdir",
            str(logdir),
            "--host",
            "127.0.0.1",
            "--port",
            str(tb_port),
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    browser = subprocess.Popen(
        [
            chromium,
            *CHROMIUM_FLAGS,
            f"--user-data-dir={profile}",
            f"--remote-debugging-port={cdp_port}",
            "--remote-debugging-address=127.0.0.1",
            "about:blank",
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        base = f"http://127.0.0.1:{tb_port}"
        _wait_http(f"{base}/data/plugins_listing", 60)
        _wait_http(f"http://127.0.0.1:{cdp_port}/json/version", 60)
        asyncio.run(_screenshots(cdp_port, base, args.out, args.wait))
    finally:
        for proc in (browser, tb):  # their own process ids
            proc.terminate()
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        shutil.rmtree(profile, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
