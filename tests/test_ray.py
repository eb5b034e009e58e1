"""The Ray backend on a two-node cluster that the tests start on this machine alone (issue 12).

The cluster: a head and a second node, 1 CPU each, started with `ray start` in a temporary folder (`--temp-dir`),
each in a session of its own; the tests stop exactly those processes (by session id, the pids recorded in the
folder) and never call `ray stop`, which would stop every Ray on the machine.

Loopback only: on Linux Ray 2.60 replaces 127.0.0.1 by the machine's routable address
(`ray._private.services.resolve_ip_for_localhost`) and then listens on every interface. Traffic here must stay on
the loopback, so `ray start` runs through a launcher that keeps 127.0.0.1 as given, and the driver (this process)
does the same; with it every Ray server listens on 127.0.0.1 only.

The bench: 2 methods x 2 datasets (tiny synthetic scenes): flow-essential (a real method, deterministic on the
CPU) and `nap` (Shift's poses after a nap, so a run is still in progress when the second node is killed).
"""

from __future__ import annotations

import dataclasses
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from contextlib import contextmanager
from pathlib import Path

import pytest
from click.testing import CliRunner

from harness.core.options import option
from tests.test_bench import TINY, Shift, ShiftOptions, metric_columns

# pytest-xdist (--dist loadgroup, pyproject addopts): the module-scoped loopback cluster is started once, on one
# worker, instead of once per worker.
pytestmark = pytest.mark.xdist_group("ray")

ray = pytest.importorskip("ray")

PROJECT = Path(__file__).resolve().parents[1]
EXTRA_METHODS = "nap=tests.test_ray:Nap,shift=tests.test_bench:Shift"
METHODS, DATASETS = ["flow-essential", "nap"], ["synthetic-forward", "synthetic-orbit"]
LAUNCHER = ("import sys; import ray._private.services as services; "
            "services.resolve_ip_for_localhost = lambda host: host; "
            "from ray.scripts.scripts import main; sys.argv = ['ray', *sys.argv[1:]]; main()")


@dataclasses.dataclass(frozen=True)
class NapOptions(ShiftOptions):
    nap_s: float = option(2.0, "seconds to sleep before returning", minimum=0.0)


class Nap(Shift):
    """Shift's poses after `nap_s` seconds."""

    name = "nap"
    Options = NapOptions
    presets = {"default": {}}

    def run(self, inputs, recorder=None, probe=None):
        time.sleep(self.options.nap_s)
        return super().run(inputs, recorder, probe)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _session_pids(sid: int) -> list[int]:
    """Processes of session `sid` (every process a `ray start` made keeps the session of its launcher)."""
    pids = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
        except OSError:
            continue
        fields = stat[stat.rindex(")") + 2:].split()
        if int(fields[3]) == sid:
            pids.append(int(entry.name))
    return pids


class LoopbackCluster:
    """A Ray cluster of this machine's processes only, bound to 127.0.0.1, in its own temp folder."""

    def __init__(self) -> None:
        # short: Ray's unix sockets live under the temp folder and their paths must stay under 108 bytes
        self.temp_dir = Path(tempfile.mkdtemp(prefix="h-ray-", dir="/tmp"))
        self.port = _free_port()
        self.address = f"127.0.0.1:{self.port}"
        self.env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(PROJECT), os.environ.get("PYTHONPATH")])),
                    "HARNESS_EXTRA_METHODS": EXTRA_METHODS, "RAY_USAGE_STATS_ENABLED": "0"}
        self.nodes: list[int] = []  # session ids, head first

    def _start(self, *args: str) -> int:
        proc = subprocess.Popen([sys.executable, "-c", LAUNCHER, "start", "--node-ip-address=127.0.0.1",
                                 "--num-cpus=1", "--object-store-memory=100000000", f"--temp-dir={self.temp_dir}",
                                 "--disable-usage-stats", *args],
                                env=self.env, start_new_session=True, stdout=subprocess.PIPE,
                                stderr=subprocess.STDOUT, text=True)
        self.nodes.append(proc.pid)  # the session id of everything this `ray start` leaves running
        out, _ = proc.communicate(timeout=120)
        if proc.returncode != 0:
            raise RuntimeError(f"ray start {' '.join(args)} failed:\n{out[-2000:]}")
        (self.temp_dir / f"pids-{proc.pid}.txt").write_text("\n".join(map(str, _session_pids(proc.pid))) + "\n")
        return proc.pid

    def start_head(self) -> None:
        self._start("--head", f"--port={self.port}", "--include-dashboard=false")

    def add_node(self) -> int:
        sid = self._start(f"--address={self.address}")
        self.wait_for_nodes(len(self.nodes))
        return sid

    def alive_nodes(self) -> int:
        out = subprocess.run([sys.executable, "-c", "import ray, sys; ray.init(address=sys.argv[1], "
                              "logging_level='ERROR'); print('alive_nodes', sum(n['Alive'] for n in ray.nodes()))",
                              self.address],
                             env={**self.env, "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0"}, capture_output=True,
                             text=True, timeout=60)
        # Ray's workers print to the driver's stdout too ("raylet has lagging heartbeats ..." on a busy machine)
        counts = [line.split()[1] for line in out.stdout.splitlines() if line.startswith("alive_nodes ")]
        if not counts:
            raise RuntimeError(f"could not count the cluster's nodes:\n{(out.stdout + out.stderr)[-2000:]}")
        return int(counts[-1])

    def wait_for_nodes(self, n: int, timeout: float = 60) -> None:
        deadline = time.time() + timeout
        while self.alive_nodes() != n:
            if time.time() > deadline:
                raise RuntimeError(f"the cluster did not reach {n} nodes")
            time.sleep(1)

    def kill_node(self, sid: int) -> None:
        """SIGKILL every process of one node: the pids recorded at its start and any it started since."""
        recorded = {int(p) for p in (self.temp_dir / f"pids-{sid}.txt").read_text().split()}
        for _ in range(3):  # a process may fork while we kill
            for pid in sorted(recorded | set(_session_pids(sid))):
                try:
                    os.kill(pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
            time.sleep(0.2)
        self.nodes.remove(sid)

    def busy_pids(self, sid: int) -> list[int]:
        """Workers of node `sid` running a bench run now (Ray titles a worker `ray::<task name>` meanwhile)."""
        busy = []
        for pid in _session_pids(sid):
            try:
                title = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")[0].decode(errors="replace")
            except OSError:
                continue
            if title.startswith("ray::") and " on synthetic-" in title:
                busy.append(pid)
        return busy

    def stop(self) -> None:
        for sid in list(self.nodes):
            self.kill_node(sid)
        import shutil

        shutil.rmtree(self.temp_dir, ignore_errors=True)


@pytest.fixture(scope="module")
def cluster():
    c = LoopbackCluster()
    try:
        c.start_head()
        c.add_node()
        yield c
    finally:
        c.stop()
        leftovers = [pid for sid in c.nodes for pid in _session_pids(sid)]
        assert not leftovers, f"cluster processes left running: {leftovers}"


@pytest.fixture
def driver(monkeypatch):
    """This process as the cluster's driver: the test methods registered, and 127.0.0.1 kept as given."""
    import ray._private.services as services

    from harness.app import registry

    monkeypatch.setattr(services, "resolve_ip_for_localhost", lambda host: host)
    monkeypatch.setenv("HARNESS_EXTRA_METHODS", EXTRA_METHODS)
    for name, target in (("nap", "tests.test_ray:Nap"), ("shift", "tests.test_bench:Shift")):
        monkeypatch.setitem(registry.METHODS, name, registry.MethodSpec(name, target, "test"))


def _bench(tmp_path: Path, name: str, backend=None, **kw):
    from harness.app import bench

    return bench.bench(METHODS, DATASETS, [0], overrides=dict(TINY), out_dir=tmp_path / name, device="cpu",
                       backend=backend, **kw)


def _ray(cluster, **kw):
    from harness.app.backends import get_backend

    return get_backend("ray", address=cluster.address, **kw)


@pytest.fixture(scope="module")
def local_table(tmp_path_factory):
    """The bench on the local backend, in this process: the table every Ray bench must match."""
    from harness.app import registry

    saved = dict(registry.METHODS)
    registry.METHODS["nap"] = registry.MethodSpec("nap", "tests.test_ray:Nap", "test")
    try:
        t0 = time.perf_counter()
        results, table, _ = _bench(tmp_path_factory.mktemp("local"), "local")
        wall = time.perf_counter() - t0
    finally:
        registry.METHODS.clear()
        registry.METHODS.update(saved)
    assert [r["status"] for r in results] == ["ok"] * 4
    return table, wall


@contextmanager
def _killer(cluster: LoopbackCluster, sid: int):
    """Kill node `sid` as soon as one of its workers runs a bench run, while the block runs; yields the list of
    the busy workers found (empty if none was)."""
    killed: list[list[int]] = []
    done = threading.Event()

    def watch():
        while not done.is_set():
            busy = cluster.busy_pids(sid)
            if busy:
                killed.append(busy)
                cluster.kill_node(sid)
                return
            time.sleep(0.05)

    thread = threading.Thread(target=watch, daemon=True)
    thread.start()
    try:
        yield killed
    finally:
        done.set()
        thread.join(timeout=30)


@pytest.mark.slow
def test_the_ray_bench_gives_the_local_table_with_its_files_on_the_driver(cluster, driver, local_table, tmp_path):
    table_local, wall_local = local_table
    t0 = time.perf_counter()
    results, table, bench_dir = _bench(tmp_path, "ray", _ray(cluster))
    wall_ray = time.perf_counter() - t0
    print(f"\nwall time of the 4-run bench: local {wall_local:.1f} s, ray (2 nodes) {wall_ray:.1f} s, "
          f"ratio {wall_ray / wall_local:.2f}")
    assert [r["status"] for r in results] == ["ok"] * 4
    assert metric_columns(table) == metric_columns(table_local)
    for r in results:
        js = Path(r["_json_path"])
        assert js.is_file() and js.is_relative_to(bench_dir)
        assert Path(r["recording"]).is_file() and Path(r["poses"]).is_file()
        assert r["bench"]["machine"] != os.uname().nodename  # a Ray node id
    assert len({r["bench"]["machine"] for r in results}) == 2  # both nodes ran runs

    # resumed: every run is finished, none runs again, the same table
    again = []
    results2, table2, _ = _bench(tmp_path, "unused", _ray(cluster), resume=bench_dir, progress=again.append)
    assert again == [] and table2 == table


@pytest.mark.slow
def test_a_node_killed_mid_bench_gives_the_same_table(cluster, driver, local_table, tmp_path):
    table_local, _ = local_table
    second = cluster.nodes[1] if len(cluster.nodes) > 1 else cluster.add_node()
    with _killer(cluster, second) as killed:
        results, table, _ = _bench(tmp_path, "ray-kill", _ray(cluster, retries=2))
    assert killed, "no run was in progress on the second node"
    assert [r["status"] for r in results] == ["ok"] * 4, [r.get("error") for r in results]
    assert metric_columns(table) == metric_columns(table_local)
    cluster.add_node()  # for the tests after this one


@pytest.mark.slow
def test_a_lost_run_after_its_retries_is_a_failed_row(cluster, driver, tmp_path):
    """With no retries, the run in progress on a killed node fails; the bench still has one row per run."""
    second = cluster.nodes[1] if len(cluster.nodes) > 1 else cluster.add_node()
    from harness.app import bench

    with _killer(cluster, second) as killed:
        results, table, _ = bench.bench(["nap"], DATASETS, [0, 1], overrides=dict(TINY), out_dir=tmp_path,
                                        device="cpu", backend=_ray(cluster, retries=0))
    assert killed, "no run was in progress on the second node"
    statuses = [r["status"] for r in results]
    assert len(results) == 4 and statuses.count("failed") >= 1 and statuses.count("ok") >= 1
    lost = [r for r in results if r["status"] == "failed"]
    assert all(r["error"].startswith("lost: its task failed after 0 retries") for r in lost)
    assert len(table.splitlines()) == 2 + 2
    cluster.add_node()


@pytest.mark.slow
def test_a_sweep_on_ray(cluster, driver, tmp_path):
    from harness.app.cli import main

    res = CliRunner().invoke(main, ["sweep", "-m", "shift", "-d", "synthetic-forward", "--grid", "offset=0,3",
                                    *[a for k, v in TINY.items() for a in ("--set", f"{k}={v}")], "--device", "cpu",
                                    "--backend", "ray", "--address", cluster.address, "--out", str(tmp_path)],
                             catch_exceptions=False)
    assert res.exit_code == 0, res.output
    assert "| synthetic-forward | shift offset=0 | 1/1 |" in res.stdout
    assert "| synthetic-forward | shift offset=3 | 1/1 |" in res.stdout


def test_an_unreachable_address_is_one_line_within_seconds(tmp_path):
    port = _free_port()  # nothing listens there
    for address, needle in ((f"127.0.0.1:{port}", f"no Ray cluster answers at 127.0.0.1:{port}"),
                            ("nowhere", "expected auto or HOST:PORT")):
        t0 = time.perf_counter()
        res = subprocess.run([sys.executable, "-m", "harness.app.cli", "bench", "--methods", "flow-essential",
                              "--datasets", "synthetic-forward", "--backend", "ray", "--address", address,
                              "--out", str(tmp_path / "out")], capture_output=True, text=True, timeout=60)
        elapsed = time.perf_counter() - t0
        assert res.returncode == 2, res.stderr
        err = res.stderr.strip()
        assert err.startswith(f"error: --address {address}: ") and needle in err and "\n" not in err, err
        assert elapsed < 15
        assert not (tmp_path / "out").exists()
