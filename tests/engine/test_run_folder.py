"""One training run per output folder: an flock taken before anything is written."""

import os
import subprocess
import sys
import textwrap
import time

import pytest
from engine_helpers import tiny_overrides

from hspose.engine.run_folder import LOCK_NAME, RunFolderBusy, claim_run_folder

ENV = {**os.environ, "OMP_WAIT_POLICY": "PASSIVE", "PYTHONUNBUFFERED": "1"}


def _snapshot(folder):
    return {p.relative_to(folder): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def test_a_claimed_folder_is_refused_to_a_second_claim_and_freed_on_release(tmp_path):
    out = tmp_path / "run"
    first = claim_run_folder(out, resume=False, force=False)
    assert (out / LOCK_NAME).read_text().strip() == str(os.getpid())
    for resume, force in ((False, False), (True, False), (False, True)):
        with pytest.raises(RunFolderBusy, match=rf"{out} is in use by another hspose train \(pid {os.getpid()}\)"):
            claim_run_folder(out, resume=resume, force=force)
    (out / "metrics.jsonl").write_text("{}\n")
    first.release()
    assert not (out / LOCK_NAME).exists()  # a finished run's folder holds only its outputs
    before = _snapshot(out)
    with pytest.raises(ValueError, match="already holds a run"):
        claim_run_folder(out, resume=False, force=False)
    assert _snapshot(out) == before
    with claim_run_folder(out, resume=True, force=False) as again:
        assert again.held
    assert _snapshot(out) == before


def test_a_lock_left_by_a_killed_run_is_free(tmp_path):
    out = tmp_path / "run"
    holder = subprocess.Popen([sys.executable, "-c", textwrap.dedent(f"""
        import time
        from hspose.engine.run_folder import claim_run_folder
        claim_run_folder({str(out)!r}, resume=False, force=False)
        open({str(out / 'checkpoints.txt')!r}, "w").close()
        time.sleep(600)
    """)], env=ENV)
    deadline = time.time() + 60
    while not (out / "checkpoints.txt").exists() and time.time() < deadline:
        time.sleep(0.02)
    with pytest.raises(RunFolderBusy):
        claim_run_folder(out, resume=True, force=False)
    holder.kill()
    holder.wait()
    assert (out / LOCK_NAME).exists()  # SIGKILL: the file stays, the kernel dropped the lock
    claim_run_folder(out, resume=True, force=False).release()


def test_force_moves_a_run_aside_and_claims_a_fresh_folder(tmp_path):
    out = tmp_path / "run"
    (out / "checkpoints").mkdir(parents=True)
    (out / "checkpoints" / "step_0000002.pt").write_bytes(b"old")
    before = _snapshot(out)
    with claim_run_folder(out, resume=False, force=True) as folder:
        assert folder.held and (out / LOCK_NAME).exists() and _snapshot(out) == {
            (out / LOCK_NAME).relative_to(out): f"{os.getpid()}\n".encode()}
        aside = [p for p in tmp_path.iterdir() if p.name.startswith("run.previous-")]
        assert len(aside) == 1 and _snapshot(aside[0]) == before  # no lock file left in the old run
        with pytest.raises(RunFolderBusy):
            claim_run_folder(out, resume=True, force=False)


_CONTENDER = textwrap.dedent("""
    import os, sys, time
    from hspose.engine.run_folder import RunFolderBusy, claim_run_folder
    out, start = sys.argv[1], sys.argv[2]
    while not os.path.exists(start):  # both processes wait here, then claim at the same moment
        time.sleep(0.0005)
    try:
        folder = claim_run_folder(out, resume=False, force=False)
    except ValueError as error:
        print(type(error).__name__, error)
        sys.exit(2)
    with open(os.path.join(out, f"owner-{os.getpid()}"), "w") as f:
        f.write("running")
    time.sleep(0.3)  # the run is live while the other process tries
    folder.release()
""")


def test_two_processes_started_together_never_both_claim(tmp_path):
    rounds = 15
    for round_ in range(rounds):
        out, start = tmp_path / f"run{round_}", tmp_path / f"start{round_}"
        procs = [subprocess.Popen([sys.executable, "-c", _CONTENDER, str(out), str(start)], env=ENV,
                                  stdout=subprocess.PIPE, text=True) for _ in range(2)]
        time.sleep(0.3)  # both are past their imports and spinning on the start file
        start.touch()
        results = [(p.wait(timeout=60), p.stdout.read()) for p in procs]
        codes = sorted(code for code, _ in results)
        assert codes == [0, 2], results
        owners = [p.name for p in out.iterdir() if p.name.startswith("owner-")]
        assert len(owners) == 1, owners
        loser = next(text for code, text in results if code == 2)
        assert "in use by another hspose train" in loser or "already holds a run" in loser, loser


@pytest.mark.slow
def test_two_train_commands_into_one_folder(synthetic_root, tmp_path):
    """The real CLI: two ``hspose train`` started together; one trains, the other exits 2 in one line."""
    empty = tmp_path / "empty.yaml"
    empty.write_text("{}\n")
    for round_ in range(2):  # each round trains once (tens of seconds); the cheap test above repeats 15 times
        out = tmp_path / f"run{round_}"
        args = sum((["--set", o] for o in tiny_overrides(synthetic_root, out, 2)), [])
        procs = [subprocess.Popen([sys.executable, "-m", "hspose.cli", "train", str(empty), *args], env=ENV,
                                  stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True) for _ in range(2)]
        results = [(p.wait(timeout=600), p.stderr.read()) for p in procs]
        assert sorted(code for code, _ in results) == [0, 2], results
        loser = next(text for code, text in results if code == 2)
        errors = [line for line in loser.splitlines() if " ERROR " in line]
        assert len(errors) == 1 and ("in use by another hspose train" in errors[0] or "already holds" in errors[0])
        lines = (out / "metrics.jsonl").read_text().splitlines()
        assert [int(line.split('"step": ')[1].split(",")[0]) for line in lines] == [1, 2]  # one run's log
        assert not (out / LOCK_NAME).exists()
