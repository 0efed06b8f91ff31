"""A 2-node Ray cluster on this machine (``ray.cluster_utils.Cluster``: a head and a second node, one CPU
each, each its own raylet process tree) extracting the demo into a loopback S3 server; and the worker
process running a shard on the second node killed (SIGKILL) in the middle of a run: Ray runs that task
again, the run completes, every shard once, the bytes those of the local executor.
"""

from __future__ import annotations

import dataclasses
import os
import signal
import sys
import threading
import time
from pathlib import Path

import pytest

from priorkit import extract, load_config
from priorkit.shards.manifest import load_manifest
from priorkit.shards.validate import validate_dir
from priorkit.storage import Location

sys.path.insert(0, str(Path(__file__).parent))
from s3server import all_objects, make_bucket, s3_server  # noqa: E402

ROOT = Path(__file__).parents[1]
FRAMES, SHARDS = 639, 32  # 15.94 s of poses at 40 Hz, 20 frames a shard
pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    ray = pytest.importorskip("ray")
    from ray.cluster_utils import Cluster

    cfg = load_config(ROOT / "examples/pittsburgh/demo.toml")
    # 40 Hz of the log's 200 Hz poses: 32 shards, a run long enough to strike in the middle of.
    cfg = cfg.replace(frames=dataclasses.replace(cfg.frames, rate_hz=40.0),
                      output=dataclasses.replace(cfg.output, frames_per_shard=20))
    local = tmp_path_factory.mktemp("local") / "demo"
    assert extract(cfg, local, workers=2).frames_written == FRAMES
    with s3_server():
        make_bucket("cluster")
        cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 1, "include_dashboard": False})
        try:
            yield cfg, local, cluster, ray
        finally:
            ray.shutdown()
            cluster.shutdown()


def _same_bytes(uri_prefix: str, local: Path) -> None:
    objects = all_objects("cluster")
    shards = sorted(p.name for p in local.glob("*.parquet"))
    got = sorted(k[len(uri_prefix):] for k in objects if k.startswith(uri_prefix) and k.endswith(".parquet"))
    assert got == shards
    for name in shards:
        assert objects[uri_prefix + name] == (local / name).read_bytes(), name


def test_two_nodes_write_the_local_executors_bytes_and_survive_a_lost_node(setup):
    cfg, local, cluster, ray = setup
    # The driver joins while the head is the only node, so it attaches to the head's raylet (both nodes
    # share 127.0.0.1): killing the second node later cannot take the driver with it.
    ray.init(address=cluster.address, include_dashboard=False, log_to_driver=False, configure_logging=False)
    second = cluster.add_node(num_cpus=1)
    cluster.wait_for_nodes()
    assert len([n for n in ray.nodes() if n["Alive"]]) == 2
    assert ray.get_runtime_context().get_node_id() != second.unique_id

    report = extract(cfg, "s3://cluster/run", executor="ray", workers=2, ray_address=cluster.address)
    assert report.ok and report.frames_written == FRAMES and len(report.written) == SHARDS
    _same_bytes("run/", local)
    assert validate_dir("s3://cluster/run").ok

    # Kill the second node's busy worker process while a shard runs in it: Ray runs that task again.
    done: dict[str, object] = {}

    def run() -> None:
        done["report"] = extract(cfg, "s3://cluster/fault", executor="ray", workers=2, ray_address=cluster.address)

    thread = threading.Thread(target=run)
    thread.start()
    where = Location("s3://cluster/fault")
    deadline = time.monotonic() + 60  # watch the second node from the start: a shard task running there
    raylet = second.all_processes["raylet"][0].process.pid
    killed = []
    while time.monotonic() < deadline and not killed:
        for pid in _children(raylet):
            if _cmdline(pid).startswith("ray::_ray_task"):
                os.kill(pid, signal.SIGKILL)
                killed.append(pid)
        time.sleep(0.02)
    listed_before = _shards_written(where)
    assert killed, "no shard task was seen running on the second node"
    thread.join(timeout=120)
    assert not thread.is_alive()
    fault = done["report"]
    assert listed_before < SHARDS, "the node was killed after the run had finished: nothing was tested"
    assert fault.ok and fault.failures == [], fault.failures
    manifest = load_manifest("s3://cluster/fault")
    assert sorted(manifest.shards) == sorted(p.name for p in local.glob("*.parquet"))
    assert sum(e.frames for e in manifest.shards.values()) == FRAMES
    _same_bytes("fault/", local)
    assert validate_dir("s3://cluster/fault").ok


def _shards_written(where: Location) -> int:
    """Shard objects written so far (the manifest is only a checkpoint, at most every 2 s)."""
    return sum(1 for name in where.list_files() if name.endswith(".parquet"))


def _children(pid: int) -> list[int]:
    out = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                with open(f"/proc/{entry}/stat") as fh:
                    ppid = int(fh.read().rsplit(")", 1)[1].split()[1])
            except (OSError, ValueError, IndexError):
                continue
            if ppid == pid:
                out.append(int(entry))
    return out


def _cmdline(pid: int) -> str:
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as fh:
            return fh.read().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return ""


def _extract_while(cfg, uri: str, cluster, action) -> tuple[object, int]:
    """Run a Ray extract into ``uri`` in a thread and call ``action()`` at once (it waits for its moment).
    Returns the report and how many shard objects were written when ``action`` returned."""
    done: dict[str, object] = {}

    def run() -> None:
        done["report"] = extract(cfg, uri, executor="ray", workers=2, ray_address=cluster.address)

    thread = threading.Thread(target=run)
    thread.start()
    where = Location(uri)
    action()  # it watches for its moment itself (a shard task running where it strikes)
    listed = _shards_written(where)
    thread.join(timeout=120)
    assert not thread.is_alive()
    return done["report"], listed


def test_a_run_survives_losing_the_second_node(setup):
    """The second node (its raylet and every worker on it) killed mid-run: its shard tasks run again on
    the head; every shard once, the local executor's bytes."""
    cfg, local, cluster, ray = setup
    if not ray.is_initialized():
        ray.init(address=cluster.address, include_dashboard=False, log_to_driver=False, configure_logging=False)
    node = cluster.add_node(num_cpus=1)
    cluster.wait_for_nodes()
    assert ray.get_runtime_context().get_node_id() != node.unique_id
    busy_before = []

    def kill_node() -> None:
        raylet = node.all_processes["raylet"][0].process.pid
        deadline = time.monotonic() + 30
        while not busy_before and time.monotonic() < deadline:  # a shard running there right now
            busy_before.extend(p for p in _children(raylet) if _cmdline(p).startswith("ray::_ray_task"))
            time.sleep(0.01)
        cluster.remove_node(node, allow_graceful=False)

    report, listed = _extract_while(cfg, "s3://cluster/node", cluster, kill_node)
    assert listed < SHARDS, "the node was killed after the run had finished: nothing was tested"
    assert busy_before, "no shard task was running on the node when it was killed"
    assert report.ok and report.failures == [], report.failures
    manifest = load_manifest("s3://cluster/node")
    assert sorted(manifest.shards) == sorted(p.name for p in local.glob("*.parquet"))
    _same_bytes("node/", local)
    assert validate_dir("s3://cluster/node").ok
