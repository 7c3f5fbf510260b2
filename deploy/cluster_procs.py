"""Find, wait for and stop the processes of ONE local Ray cluster, leaving every other Ray instance alone.

`ray stop` kills every Ray process of the machine, including an embedded `ray.init()` of a concurrent test
run. This helper instead selects the processes of the cluster started with `ray start --temp-dir TEMP_DIR`:

* roots: Ray processes (gcs_server, raylet, dashboard, monitor, log monitor, client server) whose command
  line names a path under TEMP_DIR or the cluster's GCS address (read from TEMP_DIR/ray_current_cluster);
* plus every descendant of a root: agents, workers (which rename themselves `ray::IDLE`, `ray::JobSupervisor`
  and lose the temp dir from their command line), job drivers and anything those start.

Used by deploy/local_cluster.sh; run with the venv's python (psutil comes with ray[default]).
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.util
import os
import sys
import time
from pathlib import Path

import psutil


def _say(message: str, err: bool = False) -> None:
    stream = sys.stderr if err else sys.stdout
    stream.write(message + "\n")
    stream.flush()


def gcs_address(temp_dir: Path) -> str | None:
    """The cluster's GCS address (ip:port) as `ray start --head` recorded it, or None."""
    try:
        text = (temp_dir / "ray_current_cluster").read_text().strip()
    except OSError:
        return None
    return text or None


def _tokens(cmdline: list[str]) -> list[str]:
    """Every value of a command line: args split on whitespace and on the first '='."""
    out: list[str] = []
    for arg in cmdline:
        for token in arg.split():
            out.append(token)
            if "=" in token:
                out.append(token.split("=", 1)[1])
    return out


def _ray_package_dirs() -> tuple[str, ...]:
    """The installed ray package's directory (as found and resolved), found without importing ray (slow)."""
    spec = importlib.util.find_spec("ray")
    if spec is None or not spec.submodule_search_locations:
        raise SystemExit("ray is not installed in this python: run the helper with the venv's python")
    found = os.path.abspath(next(iter(spec.submodule_search_locations)))
    return tuple({found, os.path.realpath(found)})


def _is_ray(cmdline: list[str], package_dirs: tuple[str, ...]) -> bool:
    """A process run from the ray package: a binary or script under it, or `python -m ray.<module>`."""
    if any(d + "/" in arg for arg in cmdline for d in package_dirs):
        return True
    return any(a == "-m" and b.startswith("ray.") for a, b in zip(cmdline, cmdline[1:], strict=False))


def _is_root(cmdline: list[str], dirs: tuple[str, ...], address: str | None, package_dirs: tuple[str, ...]) -> bool:
    """A Ray process whose command line names the temp dir (or a path under it) or the GCS address."""
    if not _is_ray(cmdline, package_dirs):
        return False
    for value in _tokens(cmdline):
        if address and value == address:
            return True
        if any(value == d or value.startswith(d + "/") for d in dirs):
            return True
    return False


def cluster_processes(temp_dir: Path) -> list[psutil.Process]:
    """The cluster's live processes: roots and all their descendants, never this process or its ancestors."""
    dirs = tuple({str(temp_dir), os.path.realpath(temp_dir)})
    address = gcs_address(temp_dir)
    package_dirs = _ray_package_dirs()
    me = psutil.Process()
    spared = {me.pid, *(p.pid for p in me.parents())}
    found: dict[int, psutil.Process] = {}
    for proc in psutil.process_iter(["cmdline"]):
        cmdline = proc.info.get("cmdline") or []
        if proc.pid in spared or not _is_root(cmdline, dirs, address, package_dirs):
            continue
        found[proc.pid] = proc
        try:
            for child in proc.children(recursive=True):
                if child.pid not in spared:
                    found[child.pid] = child
        except psutil.Error:
            pass
    return sorted(found.values(), key=lambda p: p.pid)


def _describe(proc: psutil.Process) -> str:
    try:
        return f"{proc.pid:>7} {' '.join(proc.cmdline())[:150]}"
    except psutil.Error:
        return f"{proc.pid:>7} (gone)"


def _has(procs: list[psutil.Process], name: str) -> bool:
    for proc in procs:
        try:
            if proc.name() == name:
                return True
        except psutil.Error:
            continue
    return False


def cmd_status(temp_dir: Path, verbose: bool) -> int:
    """Exit 0 when the cluster's GCS server runs, 1 otherwise; list the processes with --verbose."""
    procs = cluster_processes(temp_dir)
    if verbose:
        for proc in procs:
            _say(_describe(proc))
    _say(f"{len(procs)} process(es) of the cluster under {temp_dir}")
    return 0 if _has(procs, "gcs_server") else 1


def _name(proc: psutil.Process) -> str:
    try:
        return proc.name()
    except psutil.Error:
        return ""


def _terminate(procs: list[psutil.Process], grace: float) -> tuple[int, list[psutil.Process]]:
    """SIGTERM `procs`, SIGKILL those alive after `grace` s; return (how many exited on SIGTERM, survivors)."""
    for proc in procs:
        with contextlib.suppress(psutil.Error):
            proc.terminate()
    gone, alive = psutil.wait_procs(procs, timeout=grace)
    for proc in alive:
        with contextlib.suppress(psutil.Error):
            proc.kill()
    _, survivors = psutil.wait_procs(alive, timeout=5)
    return len(gone), survivors


def cmd_stop(temp_dir: Path, grace: float) -> int:
    """Stop every process of the cluster; exit 1 if any survives SIGKILL.

    In `ray stop`'s order: raylets first (their agents and workers follow them), then everything else, the GCS
    server last; each group gets SIGTERM, then SIGKILL after `grace` seconds.
    """
    procs = cluster_processes(temp_dir)
    if not procs:
        _say(f"no process of the cluster under {temp_dir} is running")
        return 0
    raylets = [p for p in procs if _name(p) == "raylet"]
    gcs = [p for p in procs if _name(p) == "gcs_server"]
    others = [p for p in procs if p not in raylets and p not in gcs]
    graceful, survivors = 0, []
    for group in (raylets, others, gcs):
        # Re-check: a process may have exited with its raylet already.
        group = [p for p in group if p.is_running()]
        n, left = _terminate(group, grace)
        graceful += n
        survivors += left
    # Anything started meanwhile (e.g. a worker being spawned while its raylet went down) goes in a last sweep.
    late = cluster_processes(temp_dir)
    if late:
        _, left = _terminate(late, 0)
        survivors += left
    _say(f"stopped {len(procs)} process(es) of the cluster under {temp_dir} ({graceful} exited on SIGTERM)")
    if survivors:
        _say(f"could not stop: {sorted(p.pid for p in survivors)}", err=True)
        return 1
    return 0


def _flag(cmdline: list[str], name: str) -> str | None:
    """The value of ``--name=value`` (or ``--name value``) on a command line."""
    for i, arg in enumerate(cmdline):
        if arg.startswith(name + "="):
            return arg.split("=", 1)[1]
        if arg == name and i + 1 < len(cmdline):
            return cmdline[i + 1]
    return None


def _raylets(temp_dir: Path) -> list[tuple[psutil.Process, list[str]]]:
    out = []
    for proc in cluster_processes(temp_dir):
        try:
            if _name(proc) == "raylet":
                out.append((proc, proc.cmdline()))
        except psutil.Error:
            continue
    return out


def nodes(temp_dir: Path) -> dict[str, str]:
    """The cluster's live nodes: node id -> the temp dir its raylet was started with (the head's or a worker's)."""
    out = {}
    for _, cmdline in _raylets(temp_dir):
        node_id, socket = _flag(cmdline, "--node_id"), _flag(cmdline, "--raylet_socket_name")
        if node_id and socket:
            out[node_id] = str(Path(socket).parent.parent.parent)  # <temp dir>/<session>/sockets/raylet
    return out


def node_processes(temp_dir: Path, node_id: str) -> list[psutil.Process]:
    """The processes of one node of the cluster: its raylet, everything under it, and the rest that names its session.

    The raylet is the one started with ``--node_id``; the rest is any process of the cluster whose command line
    names the raylet's session directory (its log monitor).
    """
    procs = cluster_processes(temp_dir)
    raylet = next(((p, c) for p, c in _raylets(temp_dir) if _flag(c, "--node_id") == node_id), None)
    if raylet is None:
        return []
    proc, cmdline = raylet
    socket = _flag(cmdline, "--raylet_socket_name") or ""
    session = str(Path(socket).parent.parent) if socket else None  # <session>/sockets/raylet
    found = {proc.pid: proc}
    with contextlib.suppress(psutil.Error):
        found.update({c.pid: c for c in proc.children(recursive=True)})
    for other in procs:
        try:
            if session and any(session + "/" in a or a.endswith(session) for a in other.cmdline()):
                found[other.pid] = other
                found.update({c.pid: c for c in other.children(recursive=True)})
        except psutil.Error:
            continue
    if any(_name(p) == "gcs_server" for p in found.values()):
        raise SystemExit(f"node {node_id} is the head (its session runs the GCS server): stop the cluster instead")
    return sorted(found.values(), key=lambda p: p.pid)


def cmd_kill_node(temp_dir: Path, node_id: str) -> int:
    """SIGKILL one worker node's processes at once, as if its machine had died; exit 1 if it has none."""
    procs = node_processes(temp_dir, node_id)
    if not procs:
        _say(f"no raylet with node id {node_id} in the cluster under {temp_dir}", err=True)
        return 1
    for proc in procs:
        with contextlib.suppress(psutil.Error):
            proc.kill()
    _, alive = psutil.wait_procs(procs, timeout=10)
    _say(f"killed node {node_id[:12]}: {len(procs)} process(es) of the cluster under {temp_dir}")
    if alive:
        _say(f"could not kill: {sorted(p.pid for p in alive)}", err=True)
        return 1
    return 0


def cmd_wait_jobs_api(address: str, timeout: float) -> int:
    """Wait until the dashboard's job API answers an authenticated request (the token is found as usual)."""
    from ray.job_submission import JobSubmissionClient

    deadline = time.monotonic() + timeout
    last: Exception | None = None
    while time.monotonic() < deadline:
        try:
            JobSubmissionClient(address).list_jobs()
            return 0
        except Exception as err:  # noqa: BLE001 - not up yet: connection refused, 404 while modules load, ...
            last = err
            time.sleep(1.0)
    _say(f"the job API at {address} did not answer within {timeout:.0f} s: {last}", err=True)
    return 1


def main(argv: list[str] | None = None) -> int:
    """Command-line entry: status | stop | nodes | kill-node | wait-jobs-api."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("status", help="exit 0 if the cluster's GCS server runs")
    p.add_argument("--temp-dir", type=Path, required=True)
    p.add_argument("-v", "--verbose", action="store_true")
    p = sub.add_parser("stop", help="stop the cluster's processes only")
    p.add_argument("--temp-dir", type=Path, required=True)
    p.add_argument("--grace", type=float, default=10.0, help="seconds between SIGTERM and SIGKILL")
    p = sub.add_parser("nodes", help="list the live nodes: node id and the temp dir of its raylet")
    p.add_argument("--temp-dir", type=Path, required=True)
    p = sub.add_parser("kill-node", help="SIGKILL one worker node (its raylet and everything under it)")
    p.add_argument("--temp-dir", type=Path, required=True)
    p.add_argument("--node-id", required=True, help="the node's id (hex), as `ray list nodes` shows it")
    p = sub.add_parser("wait-jobs-api", help="wait until the job submission API answers")
    p.add_argument("--address", required=True, help="http://host:dashboard_port")
    p.add_argument("--timeout", type=float, default=60.0)
    args = parser.parse_args(argv)
    if args.command == "status":
        return cmd_status(args.temp_dir.absolute(), args.verbose)
    if args.command == "stop":
        return cmd_stop(args.temp_dir.absolute(), args.grace)
    if args.command == "nodes":
        for node_id, where in sorted(nodes(args.temp_dir.absolute()).items(), key=lambda kv: kv[1]):
            _say(f"{node_id}  {where}")
        return 0
    if args.command == "kill-node":
        return cmd_kill_node(args.temp_dir.absolute(), args.node_id)
    return cmd_wait_jobs_api(args.address, args.timeout)


if __name__ == "__main__":
    sys.exit(main())
