"""
A run leaves no Fast DDS shared-memory segment in /dev/shm behind (a study makes thousands).

Each participant (the orchestrator's, each node process's) makes one segment,
/dev/shm/fastrtps_<16 hex digits>, with a lock file `_el` it holds open while it lives; the
participant removes both when it is destroyed. A process that exits without destroying it (a
forked node ends in os._exit, skipping the interpreter's finalisation) leaves 549 KB behind.
The segments are found by the processes that hold them during the run (/proc/PID/fd), never
by a diff of /dev/shm: other runs on the machine make and remove theirs meanwhile.
"""

import json
import os
from pathlib import Path
import subprocess
import sys

import pytest

from test_orchestrator import ROOT, SCENE  # noqa: I100

pytestmark = [pytest.mark.ros]

SHM = Path('/dev/shm')
LOCK_SUFFIX = '_el'
RUN_TIMEOUT_S = 120  # wall, one real run of short-3d-2 at --speed 5 on a loaded machine


def own_segments(pid: int) -> set[str]:
    """Return the participant segments process `pid` holds (by its open `_el` lock files)."""
    segments = set()
    try:
        fds = os.listdir(f'/proc/{pid}/fd')
    except OSError:
        return segments
    for fd in fds:
        try:
            target = os.readlink(f'/proc/{pid}/fd/{fd}')
        except OSError:
            continue
        name = Path(target).name
        if (Path(target).parent == SHM and name.startswith('fastrtps_')
                and name.endswith(LOCK_SUFFIX) and not name.startswith('fastrtps_port')):
            segments.add(name[:-len(LOCK_SUFFIX)])  # the ports are shared by all on a domain
    return segments


@pytest.mark.skipif(not SHM.is_dir() or not Path('/proc/self/fd').is_dir(),
                    reason='needs /dev/shm and /proc (Linux)')
@pytest.mark.timeout(2 * RUN_TIMEOUT_S)
def test_a_run_removes_every_segment_of_its_participants(tmp_path, wait_for):
    bag = tmp_path / 'bag'
    processes = bag / 'logs' / 'processes.json'
    argv = [sys.executable, '-m', 'needle_steering.cli', 'run', str(SCENE), '--seed', '1',
            '--record', str(bag), '--speed', '5', '--domain-id', os.environ['ROS_DOMAIN_ID']]
    proc = subprocess.Popen(argv, cwd=ROOT, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    owned: dict[str, set[str]] = {}  # participant -> the segments it held

    def every_participant_seen() -> bool:
        if proc.poll() is not None or not processes.exists():
            return proc.poll() is not None
        try:
            pids = {p['name']: p['pid'] for p in json.loads(processes.read_text())}
        except ValueError:
            return False  # being written
        pids['orchestrator'] = proc.pid
        for name, pid in pids.items():
            owned.setdefault(name, set()).update(own_segments(pid))
        return len(owned) == 5 and all(owned.values())

    try:
        assert wait_for(every_participant_seen, timeout_s=RUN_TIMEOUT_S)
        assert proc.poll() is None, 'the run ended before every segment was seen'
        _, stderr = proc.communicate(timeout=RUN_TIMEOUT_S)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, stderr
    assert 'did not stop cleanly' not in stderr, stderr  # SIGKILL would leave them, rightly
    assert all(len(segments) == 1 for segments in owned.values()), owned
    left = {name: sorted(f for s in segments for f in (s, s + LOCK_SUFFIX) if (SHM / f).exists())
            for name, segments in owned.items()}
    for files in left.values():  # this run's, their processes gone: not left to fill /dev/shm
        for name in files:
            (SHM / name).unlink(missing_ok=True)
    assert not any(left.values()), f'segments left in /dev/shm: {left}'
