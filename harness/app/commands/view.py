"""`harness view RUN`: open a run's recording (a .rrd, its .json, or a folder such as a bench) in the Rerun viewer;
`harness view --web RUN`: serve it to a browser instead (a machine without a display, e.g. a remote GPU box).
A bench folder opens as one recording per dataset, its methods overlaid (harness.app.commands.snapshot.bench_views).

--web runs the `rerun` binary of the venv as `rerun FILES --serve-web --web-viewer-port P --port G --bind ADDRESS`:
an HTTP server with Rerun's web viewer on port P and a gRPC server streaming the recording on port G. It prints the
URL to open (the page connects to the gRPC port by itself) and serves until Ctrl-C or SIGTERM, then stops the
server. The default address is 127.0.0.1: from another machine, forward both ports (`ssh -L P:127.0.0.1:P -L
G:127.0.0.1:G host`) or pass --bind 0.0.0.0 on a network you trust.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import urllib.error
import urllib.parse
import urllib.request
from pathlib import Path

import click

from harness.app.cli_common import user_errors
from harness.core.errors import HarnessError

WEB_START_TIMEOUT_S = 30.0


def find_recordings(target: Path) -> list[Path]:
    """The .rrd files of `target`: itself (a .rrd), the .rrd beside a results .json or, for a copy elsewhere
    (`harness run --json PATH`), the recording the results name, or every .rrd under a folder (sorted).
    HarnessError when there is none."""
    target = Path(target)
    if target.is_dir():
        files = sorted(target.rglob("*.rrd"))
    elif target.suffix == ".rrd":
        files = [target]
    else:
        files = [target.with_suffix(".rrd")]
        named = _named_recording(target) if not files[0].is_file() and target.is_file() else None
        if named is not None:
            files.append(named)
    files = [f for f in files if f.is_file()]
    if not files:
        raise HarnessError(f"{target}: no .rrd recording found")
    return files


def _named_recording(results_json: Path) -> Path | None:
    """The "recording" a results JSON names (relative paths from the folder it was run in); None when it is not a
    results file."""
    import json

    try:
        recording = json.loads(results_json.read_text()).get("recording")
    except (OSError, ValueError, AttributeError):
        recording = None
    return Path(recording) if isinstance(recording, str) and recording.endswith(".rrd") else None


def rerun_executable() -> str:
    """The native `rerun` binary that rerun-sdk ships (rerun_cli/rerun), else `rerun` beside this Python or on PATH.

    The native one first: `.venv/bin/rerun` is a Python wrapper that runs it as a child process, so stopping the
    wrapper would leave the viewer or web server running."""
    try:
        import rerun_cli

        native = Path(rerun_cli.__file__).with_name("rerun")
        if native.is_file() and os.access(native, os.X_OK):
            return str(native)
    except ImportError:
        pass
    beside = Path(sys.executable).with_name("rerun")
    if beside.exists():
        return str(beside)
    found = shutil.which("rerun")
    if found is None:
        raise HarnessError("the Rerun viewer (`rerun`) is not on PATH; it comes with rerun-sdk")
    return found


def web_url(host: str, web_port: int, grpc_port: int) -> str:
    """The page to open: the web viewer, told where the recording's gRPC server is."""
    proxy = f"rerun+http://{host}:{grpc_port}/proxy"
    return f"http://{host}:{web_port}/?url={urllib.parse.quote(proxy, safe='')}"


def serve_web(files: list[Path], *, web_port: int = 9090, grpc_port: int = 9876,
              bind: str = "127.0.0.1") -> tuple[subprocess.Popen, str]:
    """Start Rerun's web viewer serving `files`; returns (the server process, its URL) once the page answers.

    The caller stops the process (terminate()). HarnessError when the server exits or does not answer within
    WEB_START_TIMEOUT_S (a port already taken, for one), with the server's last message."""
    cmd = [rerun_executable(), *map(str, files), "--serve-web", "--web-viewer-port", str(web_port),
           "--port", str(grpc_port), "--bind", bind]
    env = {**os.environ, "RUST_LOG": os.environ.get("RUST_LOG", "warn")}
    # the server's messages go to an unnamed temporary file: a pipe nobody reads would fill and stall the server
    log = tempfile.TemporaryFile(mode="w+")
    proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=log, stderr=log, env=env)
    host = "127.0.0.1" if bind in ("0.0.0.0", "::") else bind
    url = web_url(host, web_port, grpc_port)
    deadline = time.monotonic() + WEB_START_TIMEOUT_S
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            log.seek(0)
            message = [line for line in log.read().strip().splitlines() if line.strip()]
            raise HarnessError(f"the web viewer stopped at start ({(message or ['no message'])[-1][:200]})")
        try:
            with urllib.request.urlopen(f"http://{host}:{web_port}/", timeout=2) as response:
                if response.status == 200:
                    return proc, url
        except (urllib.error.URLError, OSError):
            time.sleep(0.3)
    proc.terminate()
    proc.wait(timeout=10)
    raise HarnessError(f"the web viewer did not answer on port {web_port} within {WEB_START_TIMEOUT_S:.0f} s")


def _interrupt(signum, frame) -> None:
    raise KeyboardInterrupt


@click.command("view")
@click.argument("run_path", type=click.Path())
@click.option("--web", is_flag=True, help="Serve the recording to a browser (Rerun's web viewer) and print the URL.")
@click.option("--web-port", default=9090, show_default=True, type=click.IntRange(1, 65535),
              help="--web: HTTP port of the web viewer.")
@click.option("--grpc-port", default=9876, show_default=True, type=click.IntRange(1, 65535),
              help="--web: port of the gRPC server that streams the recording to the page.")
@click.option("--bind", default="127.0.0.1", show_default=True, help="--web: address to listen on.")
@user_errors
def view(run_path, web, web_port, grpc_port, bind) -> None:
    """Open a run's recording (a .rrd, its .json, or a folder such as a bench) in the Rerun viewer."""
    from harness.app.commands.snapshot import bench_views, is_bench

    target = Path(run_path)
    if target.is_dir() and is_bench(target):
        # one recording per dataset, its methods overlaid in a layout for all of them (a temporary copy: the bench
        # folder is left as it is)
        files = bench_views(target, Path(tempfile.mkdtemp(prefix="pose-harness-view-")))
    else:
        files = find_recordings(target)
    if not web:
        subprocess.Popen([rerun_executable(), *map(str, files)])
        return
    proc, url = serve_web(files, web_port=web_port, grpc_port=grpc_port, bind=bind)
    previous = signal.signal(signal.SIGTERM, _interrupt)
    try:
        click.echo(url)
        click.echo(f"serving {len(files)} recording(s); Ctrl-C stops", err=True)
        proc.wait()
    except KeyboardInterrupt:
        pass
    finally:
        signal.signal(signal.SIGTERM, previous)
        if proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
