"""tools/gates.sh, the two regression gates of `make test`: both run, the instruction gate's
output is shown, and the exit status is the time gate's when it failed, else the instruction
gate's (with a stand-in `mpc-bench` that records its calls)."""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parent.parent / "tools" / "gates.sh"

FAKE = """#!/bin/sh
echo "$*" >> "$CALLS"
case "$*" in
  *instructions*) echo "instruction gate ran"; exit "${ICOUNT_RC:-0}" ;;
  *) echo "time gate ran"; exit "${TIME_RC:-0}" ;;
esac
"""


#: what the script and the stand-in run, without taskset: the one-after-the-other path
TOOLS = ("bash", "sh", "nproc", "mktemp", "cat", "rm", "pgrep")


def _path_without_taskset(tmp_path: Path) -> str:
    folder = tmp_path / "no-taskset"
    folder.mkdir()
    for name in TOOLS:
        found = shutil.which(name)
        assert found, name
        (folder / name).symlink_to(found)
    return str(folder)


def _run(
    tmp_path: Path, time_rc: int, icount_rc: int, side_by_side: bool
) -> tuple[subprocess.CompletedProcess, list]:
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir(exist_ok=True)
    fake = bin_dir / "mpc-bench"
    fake.write_text(FAKE)
    fake.chmod(0o755)
    calls = tmp_path / "calls.txt"
    calls.write_text("")
    env = {**os.environ, "CALLS": str(calls), "TIME_RC": str(time_rc), "ICOUNT_RC": str(icount_rc)}
    if not side_by_side:
        env["PATH"] = _path_without_taskset(tmp_path)
    done = subprocess.run(
        ["bash", str(SCRIPT), str(bin_dir)], env=env, capture_output=True, text=True, timeout=60
    )
    return done, calls.read_text().splitlines()


@pytest.mark.parametrize("side_by_side", [True, False])
@pytest.mark.parametrize(
    ("time_rc", "icount_rc", "want"), [(0, 0, 0), (1, 0, 1), (0, 1, 1), (2, 1, 2), (0, 2, 2)]
)
def test_both_gates_run_and_the_status_is_the_first_failure(
    tmp_path, time_rc, icount_rc, want, side_by_side
):
    if side_by_side and (shutil.which("taskset") is None or (os.cpu_count() or 1) < 2):
        pytest.skip("side by side needs taskset and two CPUs")
    done, calls = _run(tmp_path, time_rc, icount_rc, side_by_side)
    assert done.returncode == want, done.stderr
    assert sorted(calls) == ["regress", "regress --counter instructions"]
    # the instruction gate's output comes after the time gate's, whole (side by side or not)
    assert done.stdout.splitlines() == ["time gate ran", "instruction gate ran"]


def test_a_missing_bin_argument_is_one_line():
    done = subprocess.run(["bash", str(SCRIPT)], capture_output=True, text=True, timeout=30)
    assert done.returncode != 0
    assert len(done.stderr.strip().splitlines()) == 1 and "usage" in done.stderr
