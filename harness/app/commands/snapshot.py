"""`harness snapshot RUN.rrd|RUN.json|BENCH_FOLDER [-o PNG] [--view NAME] [--time TIMELINE=VALUE]`: a PNG of what
a person sees when they open the recording, taken by the real Rerun viewer running headless.

The viewer is `rerun` from the venv (rerun-sdk ships it), started by `rerun.experimental.ViewerClient.spawn(
headless=True)` on a free port of 127.0.0.1. Without a GPU it renders through Mesa's software Vulkan driver
(lavapipe: Debian's mesa-vulkan-drivers and libvulkan1, installed by .ci/install-viewer-deps) with
WGPU_BACKEND=vulkan, which is set unless the environment says otherwise. The headless viewer draws at 1920x1080.

What is captured: the recording's own default layout (the blueprint the recorder wrote), the time cursor at the end
of the timeline the layout opens on (or where --time puts it), after the picture stops changing (images decode and
the viewer's start-up notices fade out; at most SETTLE_TIMEOUT_S). --view NAME captures one view alone (its name or
origin as the layout shows it, e.g. `images/0`, or a prefix of one view's name such as `reference` for the
comparison view; a prefix shared by several views, such as `render`, is refused with their names).

A bench folder (table.md and results.json beside its runs) gives one PNG per dataset: the runs of that dataset
opened together (they share the bench's recording id, so the methods overlay) with a layout made for all of them
(`comparison_blueprint` with every method), written as snapshot-<dataset>.png into -o DIR (default: the folder).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import socket
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import click

from harness.app.cli_common import user_errors
from harness.core.errors import HarnessError

SETTLE_TIMEOUT_S = 60.0
LOAD_TIMEOUT_S = 60.0
NOTICE_S = 6.0  # how long a shot waits after a "view not found" miss: the viewer's notice of it stays ~4 s (Rerun 0.41)


class ViewerUnavailable(HarnessError):
    """The headless viewer could not start here (no Vulkan driver, no `rerun` binary): the message says why."""


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@contextlib.contextmanager
def _output_to(path: Path) -> Iterator[None]:
    """This process's stdout and stderr file descriptors go to `path` meanwhile: the spawned viewer inherits them,
    and its start-up log lands there instead of on the user's terminal."""
    import sys

    sys.stdout.flush()
    sys.stderr.flush()
    saved = [os.dup(1), os.dup(2)]
    with open(path, "ab") as log:
        os.dup2(log.fileno(), 1)
        os.dup2(log.fileno(), 2)
    try:
        yield
    finally:
        os.dup2(saved[0], 1)
        os.dup2(saved[1], 2)
        for fd in saved:
            os.close(fd)


def _log_tail(path: Path) -> str:
    """The viewer's reason for stopping, from its log: the panic line, else the last error, else the last line."""
    try:
        lines = [ln.strip() for ln in path.read_text(errors="replace").splitlines() if ln.strip()]
    except OSError:
        return ""
    for pick in (lambda ln: "panicked at" in ln,
                 lambda ln: ("ERROR" in ln or "error:" in ln.lower()) and "XDG_RUNTIME_DIR" not in ln):
        found = [ln for ln in lines if pick(ln)]
        if found:
            return found[0][:400]
    return lines[-1][:400] if lines else ""


@contextlib.contextmanager
def headless_viewer() -> Iterator[Any]:
    """A headless Rerun viewer (rerun.experimental.ViewerClient) for the duration of the block, then quit.

    Raises ViewerUnavailable with the viewer's own reason when it cannot start (e.g. "No graphics adapter was
    found": install Mesa's Vulkan driver, .ci/install-viewer-deps)."""
    from harness.app.commands.view import rerun_executable

    try:
        from rerun.experimental import ViewerClient
    except ImportError as exc:
        raise ViewerUnavailable(f"rerun-sdk has no experimental ViewerClient ({exc})") from None
    executable = rerun_executable()
    os.environ.setdefault("WGPU_BACKEND", "vulkan")
    os.environ.setdefault("RUST_LOG", "warn")
    fd, log_name = tempfile.mkstemp(prefix="pose-harness-viewer-", suffix=".log")
    os.close(fd)
    log_path = Path(log_name)
    viewer = None
    try:
        try:
            with _output_to(log_path):
                viewer = ViewerClient.spawn(headless=True, port=_free_port(), executable_path=executable,
                                            hide_welcome_screen=True)
            viewer.get_state()  # answers only once the viewer has a graphics adapter
        except Exception as exc:  # noqa: BLE001 - whatever stopped the viewer, say it in one line
            reason = _log_tail(log_path) or str(exc).splitlines()[0]
            raise ViewerUnavailable(f"the headless Rerun viewer could not start: {reason} (without a GPU it needs "
                                    "mesa-vulkan-drivers and libvulkan1: .ci/install-viewer-deps)") from None
        yield viewer
    finally:
        if viewer is not None:
            with contextlib.suppress(Exception):
                viewer.quit(timeout=10.0)
        log_path.unlink(missing_ok=True)


def _wait_loaded(viewer: Any, timeout: float = LOAD_TIMEOUT_S) -> Any:
    deadline = time.monotonic() + timeout
    state = viewer.get_state()
    while state.loading and time.monotonic() < deadline:
        time.sleep(0.5)
        state = viewer.get_state()
    if not state.recordings:
        raise HarnessError("the viewer opened no recording from these files")
    return state


def _parse_time(spec: str | None) -> tuple[str, int] | None:
    if spec is None:
        return None
    name, sep, value = spec.partition("=")
    try:
        if not sep or not name.strip():
            raise ValueError
        return name.strip(), int(value)
    except ValueError:
        raise HarnessError(f"--time {spec}: expected TIMELINE=VALUE with an integer value, e.g. step=500") from None


def _set_time(viewer: Any, state: Any, time_spec: tuple[str, int] | None) -> None:
    """The time cursor: --time, else the end of the timeline the layout opened on (paused there)."""
    recording = next((r for r in state.recordings if r.store_id == state.active_recording), state.recordings[0])
    timelines = {t.name: t for t in recording.timelines}
    if time_spec is not None:
        name, value = time_spec
        if name not in timelines:
            have = ", ".join(sorted(timelines)) or "none"
            raise HarnessError(f"--time {name}={value}: the recording has no timeline '{name}' (it has {have})")
        viewer.set_time(name, sequence=value, play_state="paused")
        return
    current = timelines.get(recording.current_timeline)
    if current is not None and current.time_type == "sequence":
        viewer.set_time(current.name, sequence=int(current.end), play_state="paused")


def _view_id(state: Any, name: str) -> str:
    """The id of the view called `name` (or with that origin, or the one view whose name starts with it)."""
    views = [v for v in state.views if v.visible]
    for match in (lambda v: v.name == name, lambda v: v.origin.strip("/") == name.strip("/"),
                  lambda v: v.name.startswith(name)):
        found = [v for v in views if match(v)]
        if len({v.name for v in found}) > 1:
            # a prefix of several views ("render": render/50/rgb and render/50/depth) picked one of them by the
            # viewer's order: a depth map where the colour render was meant
            names = ", ".join(sorted(v.name for v in found))
            raise HarnessError(f"--view {name}: matches {len(found)} views ({names}); name one")
        if found:
            return found[0].view_id
    shown = ", ".join(sorted({v.name for v in views}))
    raise HarnessError(f"--view {name}: no such view in the layout (views: {shown})")


def _bring_to_front(viewer: Any, view_id: str) -> None:
    """Make every tab container above view `view_id` show the branch that holds it: the viewer paints (and so can
    capture) only the active tab, and a run's layout keeps images, renders, log and config behind the first tab."""
    current = viewer.get_blueprint()
    tree = current.blueprint
    parent = {}
    for path, archetypes in tree.items():
        contents = (archetypes.get("ContainerBlueprint") or {}).get("contents", [])
        # a container of one child reads back with that child's path as a plain string, not a list of one
        for child in [contents] if isinstance(contents, str) else contents:
            parent[child] = path
    node, changed = f"/view/{view_id}", False
    while node in parent:
        container = tree[parent[node]]["ContainerBlueprint"]
        if container.get("container_kind") == "Tabs" and container.get("active_tab") != node:
            container["active_tab"] = node
            changed = True
        node = parent[node]
    if changed:
        viewer.set_blueprint(tree, store_id=current.store_id)


def _settled_screenshot(viewer: Any, view_id: str | None, timeout: float = SETTLE_TIMEOUT_S) -> bytes:
    """A screenshot once two in a row are identical (images decoded, notices gone), or the last one at timeout."""
    deadline = time.monotonic() + timeout
    previous = None
    notice_gone = 0.0  # monotonic time when the viewer's last "not found" notice has faded
    while True:
        try:
            png = viewer.take_screenshot(view_id)
        except ConnectionError as exc:
            # a view just brought to the front (_bring_to_front) is "not found" until the viewer has painted it
            if view_id is None or "not found" not in str(exc).lower() or time.monotonic() > deadline:
                raise HarnessError(f"the viewer could not capture view {view_id}: {str(exc).splitlines()[0]}") from None
            # each miss also puts up a notice ("... not found for screenshot") over the view for ~4 s, unchanged
            # frame to frame, so two equal shots in that time can be of the notice (fern's render/10/rgb was)
            notice_gone = time.monotonic() + NOTICE_S
            time.sleep(0.5)
            continue
        digest = hashlib.sha256(png).digest()
        if (digest == previous and time.monotonic() >= notice_gone) or time.monotonic() > deadline:
            return png
        previous = digest
        time.sleep(0.5)


def take_snapshot(files: list[Path], out: Path, *, view: str | None = None, time_spec: str | None = None,
                  blueprint: Any = None) -> Path:
    """Open `files` (.rrd, all of one recording or not) in a fresh headless viewer and write the PNG `out`.

    blueprint: a rerun.blueprint.Blueprint to show instead of the recordings' own (a bench's overlay layout).
    A fresh viewer each time: a viewer keeps what it loaded in its catalog by recording id, and the views of a
    recording it showed before (a bench's runs of several datasets share one recording id)."""
    parsed = _parse_time(time_spec)
    with headless_viewer() as viewer, tempfile.TemporaryDirectory(prefix="pose-harness-snapshot-") as tmp:
        if blueprint is not None:
            files = [with_layout(files, blueprint, Path(tmp) / "with-layout.rrd")]
        viewer.open([str(Path(f).resolve()) for f in files])
        state = _wait_loaded(viewer)
        _set_time(viewer, state, parsed)
        view_id = _view_id(viewer.get_state(), view) if view else None
        if view_id is not None:
            _bring_to_front(viewer, view_id)
        png = _settled_screenshot(viewer, view_id)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_bytes(png)
    return out


def with_layout(files: list[Path], blueprint: Any, out: Path, recording_id: str | None = None) -> Path:
    """One .rrd with the recording data of `files` (their own blueprints left out) and `blueprint` as its active
    and default layout, under `recording_id` (default: the first file's).

    A separate .rbl does not do: the viewer files the recordings it opens under an application id of its own, and
    a blueprint file beside them stays another application's."""
    import warnings

    import rerun as rr
    from rerun.chunk import RrdReader

    from harness.app.recording import APPLICATION_ID

    readers = [RrdReader(str(f)) for f in files]
    recording_id = recording_id or readers[0].recordings()[0].recording_id
    stream = rr.RecordingStream(application_id=APPLICATION_ID, recording_id=recording_id)
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    stream.save(out)
    try:
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=".*no footer.*")
            for reader in readers:
                stream.send_chunks(reader.stream())  # the recording's chunks only, not its blueprints
        stream.send_blueprint(blueprint, make_active=True, make_default=True)
        stream.flush()
    finally:
        stream.disconnect()
    return out


# --------------------------------------------------------------------------------------------------
# Benches


def is_bench(folder: Path) -> bool:
    """A bench folder: results.json with a "runs" list (harness.app.bench writes it beside table.md)."""
    return (Path(folder) / "results.json").is_file() and Path(folder).is_dir()


def bench_runs(folder: Path) -> dict[str, list[dict]]:
    """{dataset: [run results with a recording on disk]} of a bench folder, in the bench's order."""
    try:
        runs = json.loads((Path(folder) / "results.json").read_text())["runs"]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise HarnessError(f"{folder}/results.json: not a bench's results ({exc})") from None
    out: dict[str, list[dict]] = {}
    for run in runs:
        rec = run.get("recording")
        if rec and Path(rec).is_file():
            out.setdefault(str(run["dataset"]), []).append(run)
    if not out:
        raise HarnessError(f"{folder}: no run of this bench left a recording")
    return out


def bench_blueprint(runs: list[dict]) -> Any:
    """The overlay layout of one dataset's runs of a bench: the comparison with every method, one own-frame view
    per method, the 2D views the recordings have, the metrics and every method's scores."""
    import numpy as np

    from harness.app.recording import RAW_VIEW_SPREADS, comparison_blueprint, entity_part, read_rrd_rows, view_eye

    methods = list(dict.fromkeys(str(r["method"]) for r in runs))
    eye, reference, raw_eyes = None, False, {}
    for run in runs:
        npz = Path(run.get("poses") or Path(run["recording"]).with_suffix(".npz"))
        if not npz.is_file():
            continue
        with np.load(npz) as data:
            if "ref_world_from_cam" in data and eye is None:
                reference = True
                eye = view_eye(np.asarray(data["ref_world_from_cam"], np.float64))
            poses, registered = np.asarray(data["world_from_cam"], np.float64), np.asarray(data["registered"], bool)
            raw_eyes[str(run["method"])] = view_eye(poses[registered], distance_spreads=RAW_VIEW_SPREADS,
                                                    look_ahead=False)
    entities: set[str] = set()
    timelines: set[str] = set()
    metric_timelines: dict[str, set[str]] = {}  # metric name (metrics/<method>/<name>) -> its timelines
    method_parts = {entity_part(m) for m in methods}
    for run in runs:
        for entity, rows in read_rrd_rows(run["recording"]).items():
            entities.add(entity)
            timelines |= set(rows) - {"static", "log_time"}
            parts = entity.split("/", 2)
            if parts[0] == "metrics" and len(parts) == 3 and parts[1] in method_parts:
                metric_timelines.setdefault(parts[2], set()).update(set(rows) - {"static", "log_time"})
    views: dict[str, list[str]] = {}
    for entity in sorted(entities, key=_natural):
        parts = entity.split("/")
        if parts[0] == "images" and len(parts) == 2:
            views.setdefault("images", []).append(entity)
        elif parts[0] in ("matches", "flow", "render") and len(parts) == 3 and parts[1] in methods:
            views.setdefault(parts[0], []).append(entity)
        elif parts[0] == "render" and len(parts) == 4 and parts[1] in methods:
            views.setdefault("render", []).append(entity)
    views3d = {"pair": [f"pair/{m}" for m in methods if f"pair/{m}" in entities]}
    timeline = "frame" if "frame" in timelines else ("step" if "step" in timelines else None)
    return comparison_blueprint(methods, reference=reference, eye=eye, raw_eyes=raw_eyes, views=views,
                                views3d={k: v for k, v in views3d.items() if v}, documents=True, timeline=timeline,
                                metrics=[m for m, tl in sorted(metric_timelines.items(), key=lambda kv: _natural(kv[0]))
                                         if timeline in tl], overlay=True)


def bench_views(folder: Path, out_dir: Path) -> list[Path]:
    """One .rrd per dataset of a bench in `out_dir`: its runs overlaid with bench_blueprint, each dataset under a
    recording id of its own (the bench's runs share one, so the viewer would pile every dataset's reference into one
    view)."""
    from harness.app.runner import safe_name

    written = []
    for dataset, runs in bench_runs(folder).items():
        files = [Path(r["recording"]) for r in runs]
        out = Path(out_dir) / f"{safe_name(dataset)}.rrd"
        rid = f"{Path(folder).name}-{safe_name(dataset)}"
        written.append(with_layout(files, bench_blueprint(runs), out, recording_id=rid))
    return written


def _natural(text: str) -> list:
    import re

    return [int(p) if p.isdigit() else p for p in re.split(r"(\d+)", text)]


def snapshot_target(target: Path, out: Path | None = None, *, view: str | None = None,
                    time_spec: str | None = None) -> list[Path]:
    """`harness snapshot`: the PNGs written for a .rrd / results .json (one) or a bench folder (one per dataset)."""
    from harness.app.commands.view import find_recordings

    target = Path(target)
    _parse_time(time_spec)  # a bad --time is refused before the viewer starts
    if target.is_dir() and is_bench(target):
        per_dataset = bench_runs(target)
        folder = Path(out) if out is not None else target
        from harness.app.runner import safe_name

        written = []
        for dataset, runs in per_dataset.items():  # one viewer each: the runs share the bench's recording id
            png = folder / f"snapshot-{safe_name(dataset)}.png"
            files = [Path(r["recording"]) for r in runs]
            written.append(take_snapshot(files, png, view=view, time_spec=time_spec,
                                         blueprint=bench_blueprint(runs)))
        return written
    files = find_recordings(target)
    if len(files) > 1:
        raise HarnessError(f"{target}: {len(files)} recordings; give one .rrd/.json, or a bench folder")
    png = Path(out) if out is not None else files[0].with_suffix(".png")
    return [take_snapshot(files, png, view=view, time_spec=time_spec)]


@click.command("snapshot")
@click.argument("target", type=click.Path())
@click.option("-o", "--out", "out", default=None, type=click.Path(),
              help="PNG to write (default: beside the recording); for a bench folder, the folder for its PNGs.")
@click.option("--view", default=None, metavar="NAME",
              help="Capture only this view (its name, its origin or a prefix of one name, e.g. images/0, "
                   "render/50/rgb, reference), not the whole viewer.")
@click.option("--time", "time_spec", default=None, metavar="TIMELINE=VALUE",
              help="Put the time cursor here (e.g. step=500); default: the end of the timeline the layout opens on.")
@user_errors
def snapshot(target, out, view, time_spec) -> None:
    """Save a PNG of a recording (RUN.rrd, RUN.json or a bench folder) as the Rerun viewer shows it (headless)."""
    for png in snapshot_target(Path(target), Path(out) if out else None, view=view, time_spec=time_spec):
        click.echo(str(png))
