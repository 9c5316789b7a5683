"""Where a run's recording goes: the viewer modes, one recording id, and DIR/run.rrd.

`hil run|simulate --rerun MODE`:

* `spawn`: the desktop viewer (`rerun --bind 127.0.0.1`), where a display exists; the default there.
  An already running viewer on the port is used as it is.
* `serve`: the web viewer and its gRPC server on 127.0.0.1 (`rerun --serve-web --bind 127.0.0.1`); the
  URL is printed, and it stays up after the run until Ctrl-C.
* `connect URL`: an existing viewer or server (default rerun+http://127.0.0.1:9876/proxy).
* `save`: no viewer, the recording only; the default without a display.
* `off`: no recording at all.

Every mode but `off` writes DIR/run.rrd. Live, the monitor writes DIR/rerun/live.rrd (and streams
to the viewer); at the end the launcher writes what only the nodes know to DIR/rerun/final.rrd and
merges the two with `rerun rrd merge`, which also repairs a part left without its footer by a
killed writer. Both parts are one recording: one application id, one recording id, chosen here.
"""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
import time
import urllib.parse
import uuid
from dataclasses import asdict, dataclass
from pathlib import Path

from hil.errors import ConfigError
from hil.viz.layout import APP_ID

MODES = ("spawn", "serve", "connect", "save", "off")
VIEWER_PORT = 9876
DEFAULT_URL = f"rerun+http://127.0.0.1:{VIEWER_PORT}/proxy"
HOST = "127.0.0.1"  # every server binds here, nowhere else
PLAN_FILE = "recording.json"
PARTS_DIR = "rerun"
RRD_FILE = "run.rrd"
START_S = 15.0


@dataclass
class Plan:
    """What every writer of one run's recording shares (DIR/rerun/recording.json)."""

    mode: str
    application_id: str
    recording_id: str
    url: str | None  # the gRPC proxy to stream to, or None (save)
    web_url: str | None = None  # serve: what to open in a browser

    def save(self, out: Path) -> None:
        d = out / PARTS_DIR
        d.mkdir(parents=True, exist_ok=True)
        (d / PLAN_FILE).write_text(json.dumps(asdict(self), indent=1) + "\n")

    @staticmethod
    def load(out: Path) -> Plan | None:
        p = out / PARTS_DIR / PLAN_FILE
        return Plan(**json.loads(p.read_text())) if p.exists() else None


def has_display() -> bool:
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def parse_mode(words: list[str] | None) -> tuple[str, str | None]:
    """`--rerun` words to (mode, url); no flag: spawn with a display, else save."""
    if not words:
        return ("spawn" if has_display() else "save"), None
    mode, rest = words[0], words[1:]
    if mode not in MODES:
        raise ConfigError("--rerun", f"unknown mode {mode!r}; one of {', '.join(MODES)}")
    if mode == "connect":
        if len(rest) > 1:
            raise ConfigError("--rerun", "connect takes one URL")
        url = rest[0] if rest else DEFAULT_URL
        if not url.startswith(("rerun://", "rerun+http://", "rerun+https://")):
            raise ConfigError("--rerun", f"connect URL {url!r} must start with rerun+http:// (or rerun://)")
        return mode, url
    if rest:
        raise ConfigError("--rerun", f"{mode} takes no URL")
    if mode == "spawn" and not has_display():
        raise ConfigError("--rerun", "spawn needs a display (DISPLAY or WAYLAND_DISPLAY); use serve or save")
    return mode, None


def rerun_exe() -> str:
    """The `rerun` CLI binary that ships in the rerun-sdk wheel (no PATH needed)."""
    try:
        import rerun_cli

        exe = Path(rerun_cli.__file__).with_name("rerun")
        if exe.is_file():
            return str(exe)
    except ImportError:
        pass
    found = shutil.which("rerun")
    if not found:
        raise RuntimeError("the rerun CLI is not installed (pip install 'rerun-sdk>=0.46,<0.47')")
    return found


def free_port() -> int:
    with socket.socket() as s:
        s.bind((HOST, 0))
        return int(s.getsockname()[1])


def listening(port: int) -> bool:
    with socket.socket() as s:
        s.settimeout(0.2)
        return s.connect_ex((HOST, port)) == 0


def _wait_listening(proc: subprocess.Popen, ports: list[int], log: Path) -> None:
    t_end = time.monotonic() + START_S
    while not all(listening(p) for p in ports):
        if proc.poll() is not None or time.monotonic() > t_end:
            tail = log.read_text(errors="replace")[-1500:] if log.exists() else ""
            raise RuntimeError(f"the Rerun viewer did not start listening on {HOST}:{ports}\n{tail}")
        time.sleep(0.05)


class Viewer:
    """The viewer or server this run started, if any (spawn, serve)."""

    def __init__(self, mode: str, url: str | None, out: Path) -> None:
        self.mode = mode
        self.url = url
        self.web_url: str | None = None
        self.proc: subprocess.Popen | None = None
        self.out = out

    @staticmethod
    def start(mode: str, url: str | None, out: Path) -> Viewer:
        v = Viewer(mode, url, out)
        if mode == "spawn":
            v.url = f"rerun+http://{HOST}:{VIEWER_PORT}/proxy"
            if not listening(VIEWER_PORT):
                # Detached: the window stays open after the run, as a desktop viewer should.
                v._popen([rerun_exe(), "--bind", HOST, "--port", str(VIEWER_PORT), "--expect-data-soon",
                          "--hide-welcome-screen"], [VIEWER_PORT], detach=True)
        elif mode == "serve":
            grpc, web = free_port(), free_port()
            v.url = f"rerun+http://{HOST}:{grpc}/proxy"
            v.web_url = f"http://{HOST}:{web}/?url={urllib.parse.quote(v.url, safe='')}"
            v._popen([rerun_exe(), "--serve-web", "--bind", HOST, "--port", str(grpc), "--web-viewer-port", str(web)],
                     [grpc, web], detach=False)
        return v

    def _popen(self, cmd: list[str], ports: list[int], detach: bool) -> None:
        log = self.out / "logs" / f"rerun-{self.mode}.log"
        log.parent.mkdir(parents=True, exist_ok=True)
        with log.open("w") as f:
            # Its own session: a terminal's Ctrl-C goes to hil, which then stops a served viewer itself.
            self.proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=f, stderr=subprocess.STDOUT,
                                         start_new_session=True)
        _wait_listening(self.proc, ports, log)
        if detach:
            self.proc = None  # not ours to stop

    def stop(self) -> None:
        if self.proc is None or self.proc.poll() is not None:
            return
        self.proc.terminate()
        try:
            self.proc.wait(5.0)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()


def new_plan(mode: str, url: str | None) -> Plan:
    return Plan(mode=mode, application_id=APP_ID, recording_id=str(uuid.uuid4()), url=url)


def open_stream(plan: Plan, path: Path, make_default: bool = False):
    """A RecordingStream of the plan's recording, to `path` and, live, to the plan's URL."""
    import rerun as rr

    rec = rr.RecordingStream(plan.application_id, recording_id=plan.recording_id, make_default=make_default)
    path.parent.mkdir(parents=True, exist_ok=True)
    sinks = [rr.FileSink(str(path))]
    if plan.url:
        sinks.append(rr.GrpcSink(plan.url))
    rec.set_sinks(*sinks)
    return rec


def close_stream(rec: object) -> None:
    rec.flush(timeout_sec=10.0)  # type: ignore[attr-defined]
    rec.disconnect()  # type: ignore[attr-defined]


def merge(parts: list[Path], out: Path) -> str | None:
    """`rerun rrd merge parts -o out` (repairs a part without footer); None, or what went wrong."""
    parts = [p for p in parts if p.exists() and p.stat().st_size > 0]
    if not parts:
        return "no recording was written"
    tmp = out.with_suffix(".tmp.rrd")
    env = {**os.environ, "RUST_LOG": "warn"}
    r = subprocess.run([rerun_exe(), "rrd", "merge", *map(str, parts), "-o", str(tmp)], capture_output=True,
                       text=True, env=env, stdin=subprocess.DEVNULL, timeout=300)
    if r.returncode != 0 or not tmp.exists():
        return f"rerun rrd merge failed: {(r.stderr or r.stdout).strip()[-500:]}"
    tmp.replace(out)
    return None


def verify(path: Path) -> str | None:
    r = subprocess.run([rerun_exe(), "rrd", "verify", str(path)], capture_output=True, text=True,
                       env={**os.environ, "RUST_LOG": "warn"}, stdin=subprocess.DEVNULL, timeout=300)
    return None if r.returncode == 0 else (r.stderr or r.stdout).strip()[-500:]


def open_command(out: Path) -> str:
    return f"rerun {out / RRD_FILE}"


def wait_for_interrupt(message: str) -> None:
    """Serve: keep the web viewer up after the run until Ctrl-C (or SIGTERM)."""
    print(message, flush=True)
    try:
        while True:
            time.sleep(0.5)
    except KeyboardInterrupt:
        pass
    sys.stdout.flush()
