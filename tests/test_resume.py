"""Runs that survive: checkpoint, resume, Ctrl-C, kill -9, divergence, bad --resume input."""

import csv
import fcntl
import json
import os
import signal
import subprocess
import sys
import time
import types
from pathlib import Path

import pytest
import torch
from typer.testing import CliRunner

import cli
import envs
import harness.runfolder
import harness.train
import man

runner = CliRunner()
RUN = ["--dims", "3", "--learning-starts", "100", "--hidden", "16", "--eval-every", "1000",
       "--eval-episodes", "5", "--checkpoint-every", "500", "--quiet"]


def man_(*args):
    return runner.invoke(cli.app, [str(a) for a in args])


def same_weights(a, b):
    wa, wb = (torch.load(path, weights_only=True) for path in (a, b))
    return all(torch.equal(wa[part][k], wb[part][k]) for part in wa for k in wa[part])


def same_run(a, b):
    """The same metrics.csv, bit for bit, and the same final and best weights."""
    assert (a / "metrics.csv").read_bytes() == (b / "metrics.csv").read_bytes()
    assert same_weights(a / "model.pt", b / "model.pt") and same_weights(a / "best.pt", b / "best.pt")


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    out = tmp_path_factory.mktemp("ref") / "run"
    assert man_("train", "maze", "--steps", 6000, *RUN, "--out", out).exit_code == 0
    return out


def start(out):
    """``man train`` in its own process; returns once it has written its first checkpoint."""
    process = subprocess.Popen([sys.executable, "-m", "cli", "train", "maze", "--steps", "6000", *RUN, "--out",
                                str(out)],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 120
    while not (out / "checkpoint.pt").exists():
        assert process.poll() is None and time.time() < deadline, process.communicate()
        time.sleep(0.02)
    assert process.poll() is None  # interrupted for real, not after the end
    return process


@pytest.mark.parametrize("how", ["SIGINT", "SIGTERM", "SIGKILL"])
def test_interrupted_and_resumed_equals_uninterrupted(how, reference, tmp_path):
    out = tmp_path / "run"
    process = start(out)
    process.send_signal(getattr(signal, how))
    _, stderr = process.communicate(timeout=60)
    if how != "SIGKILL":  # Ctrl-C and kill (SIGTERM): a checkpoint and the command that resumes
        assert process.returncode == 128 + getattr(signal, how)
        assert f"man train --resume {out}" in stderr
    else:
        assert process.returncode == -signal.SIGKILL
        with open(out / "metrics.csv", "a") as f:
            f.write("59")  # a row cut off in the middle by the kill
    assert not (out / "model.pt").exists()
    result = man_("train", "--resume", out)
    assert result.exit_code == 0, result.output
    same_run(reference, out)


def test_a_run_in_progress_refuses_a_second_man_train_on_its_folder(reference, tmp_path):
    """Two processes on one folder would write one checkpoint.pt.tmp at once and rename a mix
    of the two (it happened: 'man compare' run again while its first runs still went)."""
    out = tmp_path / "run"
    process = start(out)
    try:
        for args in (["--resume", out], ["maze", "--steps", 6000, *RUN, "--out", out, "--force"]):
            result = man_("train", *args)
            assert result.exit_code == 2 and f"{out} is in use: another 'man train' is training it" in result.stderr, \
                result.output
            assert len(result.stderr.strip().splitlines()) == 1, result.stderr
        assert (out / "checkpoint.pt").is_file() and (out / "metrics.csv").is_file()  # --force deleted nothing
    finally:
        process.send_signal(signal.SIGINT)
        process.communicate(timeout=60)
    assert process.returncode == 128 + signal.SIGINT
    result = man_("train", "--resume", out)  # the first has ended, and its hold with it
    assert result.exit_code == 0, result.output
    same_run(reference, out)


def test_an_interrupted_comparison_resumes_its_runs_from_their_checkpoints(reference, tmp_path):
    run = tmp_path / "c" / "maze-3d-man-s0"  # the folder 'man compare' gives this run
    process = start(run)
    process.send_signal(signal.SIGKILL)
    process.communicate(timeout=60)
    result = man_("compare", "maze", "--agents", "man", "--seeds", 1, "--steps", 6000, *RUN, "--out", tmp_path / "c")
    assert result.exit_code == 0, result.output
    assert "(1 resumed from its checkpoint)" in " ".join(result.output.split())
    same_run(reference, run)


def test_a_comparison_killed_stops_its_runs_at_a_checkpoint(reference, tmp_path):
    """``kill PID`` of 'man compare' reaches it alone: it passes the SIGTERM on to each run under
    way, which writes a checkpoint and stops, and exits 143; the same command goes on. (Before,
    the comparison died and left its runs going, and a second one wrote beside them.)"""
    out = tmp_path / "c"
    run = out / "maze-3d-man-s0"
    compare = [str(a) for a in ("compare", "maze", "--agents", "man", "--seeds", 1, "--steps", 6000, *RUN, "--out",
                                out)]
    process = subprocess.Popen([sys.executable, "-m", "cli", *compare], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                               text=True)
    deadline = time.time() + 120
    while not (run / "checkpoint.pt").exists():
        assert process.poll() is None and time.time() < deadline, process.communicate()
        time.sleep(0.02)
    process.send_signal(signal.SIGTERM)
    _, stderr = process.communicate(timeout=60)
    assert process.returncode == 143 and "interrupted; 1 runs unfinished" in stderr, stderr
    assert not (run / "model.pt").exists()  # stopped, not left to run to its end
    fd = os.open(run, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)  # and gone: no 'man train' holds the folder any more
    finally:
        os.close(fd)
    result = man_(*compare)
    assert result.exit_code == 0, result.output
    assert "(1 resumed from its checkpoint)" in " ".join(result.output.split()), result.output
    same_run(reference, run)


def test_a_finished_run_drops_its_checkpoint_when_asked(tmp_path):
    out = tmp_path / "r"
    assert man_("train", "maze", "--steps", 300, *RUN, "--drop-checkpoint", "--out", out).exit_code == 0
    assert (out / "summary.json").is_file() and not (out / "checkpoint.pt").exists()
    result = man_("train", "--resume", out, "--steps", 600)
    assert result.exit_code == 2 and "has no checkpoint.pt" in result.output


def test_resume_lengthens_a_finished_run_and_refuses_other_options(reference, tmp_path):
    short = tmp_path / "short"
    assert man_("train", "maze", "--steps", 5000, *RUN, "--out", short).exit_code == 0  # its best: step 4000
    for args, words in [(["--lr", "0.1"], "--lr would change"), (["maze"], "ENV would change"),
                        (["--steps", "100"], "only be lengthened")]:
        result = man_("train", "--resume", short, *args)
        assert result.exit_code == 2 and words in result.stderr, result.stderr
    before = {p.name: p.read_bytes() for p in short.iterdir()}
    result = man_("train", "--resume", short)  # finished, and no --steps beyond it: left alone
    assert result.exit_code == 0 and "nothing to continue" in result.output
    assert {p.name: p.read_bytes() for p in short.iterdir()} == before
    # best.pt of rows the checkpoint does not hold
    (short / "best.pt").write_bytes((reference / "model.pt").read_bytes())
    before_wall = json.loads((short / "summary.json").read_text())["wall_s"]
    assert man_("train", "--resume", short, "--steps", 6000, "--threads", 2).exit_code == 0  # a machine with more cores
    same_run(reference, short)  # best.pt comes back from the checkpoint
    assert json.loads((short / "config.json").read_text())["threads"] == 2
    summary = json.loads((short / "summary.json").read_text())
    assert summary["wall_s"] >= before_wall + summary["wall_s_resumed"] - 0.5  # the whole run's, not this part's

def test_a_crash_while_writing_keeps_the_previous_checkpoint(reference, tmp_path, monkeypatch):
    out = tmp_path / "run"
    for name in ("config.json", "checkpoint.pt", "metrics.csv", "eval.csv"):
        (out / name).parent.mkdir(exist_ok=True)
        (out / name).write_bytes((reference / name).read_bytes())
    good = (out / "checkpoint.pt").read_bytes()

    def dies_half_way(obj, path):
        with open(path, "wb") as f:
            f.write(b"half a checkpoint")
        raise OSError("disk full")

    monkeypatch.setattr(harness.runfolder.torch, "save", dies_half_way)
    trainer = man.Trainer(envs.MazeEnv(3), man.Config(steps=10, hidden=(16,)))
    with pytest.raises(OSError):
        harness.runfolder.save_checkpoint(out, trainer,
                                          types.SimpleNamespace(metric_rows=[], eval_rows=[], best_weights=None,
                                                                              wall_s=lambda: 0.0))
    assert (out / "checkpoint.pt").read_bytes() == good


def test_divergence_stops_with_the_step_and_keeps_the_last_good_checkpoint(tmp_path):
    out = tmp_path / "run"
    result = man_("train", "maze", "--steps", 3000, "--lr", "1e30", "--learning-starts", "50",
                  "--checkpoint-every", "50", "--hidden", "16", "--quiet", "--out", out)
    assert result.exit_code == 1, result.output
    assert "at step" in result.stderr and "Traceback" not in result.output
    state = torch.load(out / "checkpoint.pt", weights_only=True)
    assert all(torch.isfinite(w).all() for w in state["agent"]["online"].values())


def test_divergence_before_any_checkpoint_says_none_was_kept(tmp_path):
    result = man_("train", "maze", "--steps", 3000, "--lr", "1e30", "--learning-starts", "50",
                  "--checkpoint-every", "0", "--hidden", "16", "--quiet", "--out", tmp_path / "run")
    assert result.exit_code == 1 and "no checkpoint had been written yet" in result.stderr, result.stderr
    assert not (tmp_path / "run" / "checkpoint.pt").exists()


def test_metrics_csv_grows_row_by_row_before_any_checkpoint(tmp_path):
    out = tmp_path / "run"
    process = subprocess.Popen([sys.executable, "-m", "cli", "train", "maze", "--steps", "100000", "--checkpoint-every",
                                "0",
                                "--eval-every", "0", "--hidden", "16", "--quiet", "--out", str(out)],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    deadline, metrics = time.time() + 60, out / "metrics.csv"
    try:
        while not (metrics.exists() and metrics.read_text().count("\n") >= 3):
            assert process.poll() is None and time.time() < deadline
            time.sleep(0.01)
        seen = metrics.stat().st_size
    finally:
        process.kill()
        process.communicate()
    assert seen < 4096  # flushed per row, not when an 8 KB buffer fills
    assert not (out / "checkpoint.pt").exists()


def test_a_resumed_part_s_files_hold_the_checkpoint_s_rows_before_its_first_new_row(tmp_path):
    """A resumed run rewrites metrics.csv and eval.csv from its checkpoint's rows: on disk at once,
    not when the next evaluation flushes them (until then, `tail eval.csv` showed an empty file,
    and a run killed before it left one)."""
    import harness.display

    trainer = man.Trainer(envs.MazeEnv(2), man.Config(hidden=(8,)))
    rows = ([[30, 1, -2.5, 30, 0]], [[100, 4.0, 0.5, 10]])  # an episode's, an evaluation's
    monitor = harness.display.Monitor(tmp_path, trainer, None, None, rows=rows)
    assert (tmp_path / "metrics.csv").read_text().splitlines()[1:] == ["30,1,-2.5,30,0"]
    assert (tmp_path / "eval.csv").read_text().splitlines()[1:] == ["100,4.0,0.5,10"]
    monitor.close()


def test_a_reader_of_stdout_that_goes_away_costs_no_file(tmp_path):
    """``man train maze | head -1``: the pipe closes before the run prints anything."""
    out = tmp_path / "run"
    process = subprocess.Popen([sys.executable, "-m", "cli", "train", "maze", "--steps", "300", "--learning-starts",
                                "100",
                                "--hidden", "16", "--eval-episodes", "2", "--out", str(out)],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    process.stdout.close()
    process.communicate(timeout=120)
    assert process.returncode == 0
    assert sorted(p.name for p in out.iterdir()) == sorted(harness.runfolder.RUN_FILES)


BAD_RESUME = ["missing folder", "no checkpoint", "truncated", "corrupt", "other format", "other env", "config not json"]


@pytest.mark.parametrize("problem", BAD_RESUME)
def test_bad_resume_is_one_line_exit_2_and_touches_nothing(problem, reference, tmp_path):
    out = tmp_path / "run"
    if problem != "missing folder":
        out.mkdir()
        for name in ("config.json", "metrics.csv", "eval.csv"):
            (out / name).write_bytes((reference / name).read_bytes())
    checkpoint = (reference / "checkpoint.pt").read_bytes()
    if problem == "truncated":
        (out / "checkpoint.pt").write_bytes(checkpoint[: len(checkpoint) // 2])
    elif problem == "corrupt":
        (out / "checkpoint.pt").write_bytes(os.urandom(4096))
    elif problem == "other format":
        state = torch.load(reference / "checkpoint.pt", weights_only=True)
        torch.save({**state, "format": 99}, out / "checkpoint.pt")
    elif problem == "other env":
        other = tmp_path / "cartpole"
        assert man_("train", "CartPole-v1", "--steps", 60, "--checkpoint-every", 50, "--hidden", 8,
                    "--eval-episodes", 1, "--quiet", "--out", other).exit_code == 0
        (out / "checkpoint.pt").write_bytes((other / "checkpoint.pt").read_bytes())
    elif problem == "config not json":
        (out / "checkpoint.pt").write_bytes(checkpoint)
        (out / "config.json").write_text("{")
    before = {p.name: p.read_bytes() for p in out.iterdir()} if out.exists() else None
    result = man_("train", "--resume", out)
    assert result.exit_code == 2, result.output
    if problem == "config not json":
        assert "config.json cannot be read, it is damaged" in result.stderr  # the damaged file, named
    if problem == "other format":  # refused before the trainer is built, saying why
        assert f"checkpoint format 99, this man reads format {man.CHECKPOINT_FORMAT}: another version of man wrote it" \
            in result.stderr, result.stderr
    assert "Traceback" not in result.output and len(result.stderr.strip().splitlines()) == 1, result.stderr
    assert ({p.name: p.read_bytes() for p in out.iterdir()} if out.exists() else None) == before


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_ctrl_c_or_sigterm_while_starting_is_one_line_and_writes_nothing(tmp_path, signum):
    """Ctrl-C or SIGTERM in the second or two it takes to import torch."""
    process = subprocess.Popen([sys.executable, "-m", "cli", "train", "maze", "--out", str(tmp_path / "run")],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    # the signal once torch's library is loaded, while its import goes on (a second here), not
    # after a fixed wait: a fast machine is done importing in less time than a slow one's wait
    maps, deadline = Path(f"/proc/{process.pid}/maps"), time.time() + 60
    while maps.exists() and "libtorch" not in maps.read_text(errors="replace"):
        assert process.poll() is None and time.time() < deadline, process.communicate()
        time.sleep(0.001)
    process.send_signal(signum)
    _, stderr = process.communicate(timeout=60)
    assert process.returncode == 128 + signum, stderr
    assert stderr.strip() == "man: interrupted while starting; nothing was written", stderr
    assert not (tmp_path / "run").exists()


def test_ctrl_c_while_making_the_envs_is_one_line_and_writes_nothing(tmp_path, monkeypatch):
    make_env = harness.train.make_env

    def slow_make_env(*args):  # Ctrl-C comes while the envs are made (an Atari emulator takes a second)
        os.kill(os.getpid(), signal.SIGINT)
        return make_env(*args)

    monkeypatch.setattr(harness.train, "make_env", slow_make_env)
    handler = signal.getsignal(signal.SIGINT)
    result = man_("train", "maze", "--steps", 100, "--out", tmp_path / "run")
    assert result.exit_code == 130 and "interrupted before training started; nothing was written" in result.stderr
    assert not (tmp_path / "run").exists()
    assert signal.getsignal(signal.SIGINT) is handler  # Ctrl-C is the test's own again


def test_plain_progress_lines_where_stdout_is_not_a_terminal(tmp_path):
    """``nohup man train ... > log``: the log says how far the run is while it runs."""
    out = tmp_path / "run"
    process = subprocess.Popen([sys.executable, "-m", "cli", "train", "maze", "--dims", "3", "--steps", "100000",
                                "--hidden", "16", "--eval-every", "0", "--log-every", "1", "--out", str(out)],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        first = process.stdout.readline()
        lines = [process.stdout.readline() for _ in range(2)]  # each within seconds, not at the end
        assert process.poll() is None
    finally:
        process.send_signal(signal.SIGTERM)
        process.communicate(timeout=60)
    assert first.startswith(f"MAN on maze 3-D: 100,000 steps; run folder {out}"), first
    for line in lines:
        assert line.startswith("step ") and "/100,000 (" in line and " steps/s · " in line and " · ε " in line, line
    steps = [int(line.split()[1].split("/")[0].replace(",", "")) for line in lines]
    assert 0 < steps[0] < steps[1] < 100_000


def scalars(run_dir) -> dict:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(run_dir / "tensorboard"))
    events.Reload()
    return {tag: [(e.step, e.value) for e in events.Scalars(tag)] for tag in events.Tags()["scalars"]}


def test_a_part_resumed_within_the_second_its_log_began_is_read_after_it(tmp_path):
    """TensorBoard reads a run's event files in the order of their names (the second each was made,
    then the host, then the process id as text): the first part's file, made in this second by a
    process whose id sorts after ours, holds steps 1-5; resumed at step 3, the second part logs 4
    and 5 again. Read in the wrong order, the first part's steps would follow the second's."""
    pytest.importorskip("tensorboard")
    from torch.utils.tensorboard import SummaryWriter

    from harness.display import tensorboard_writer

    first = SummaryWriter(str(tmp_path / "made"))
    for step in range(1, 6):
        first.add_scalar("train/return", -step, step)
    first.close()
    (made,) = (tmp_path / "made").iterdir()
    fields = made.name.split(".")
    fields[3], fields[-2] = str(int(time.time()) + 1), "9" * 9  # this second (or the next), a later process
    (tmp_path / "run" / "tensorboard").mkdir(parents=True)
    made.rename(tmp_path / "run" / "tensorboard" / ".".join(fields))
    second = tensorboard_writer()(tmp_path / "run", 3)
    for step in (4, 5):
        second.add_scalar("train/return", 10 * step, step)
    second.close()
    assert scalars(tmp_path / "run")["train/return"] == [(1, -1), (2, -2), (3, -3), (4, 40), (5, 50)]


def test_tensorboard_logs_the_csv_columns_and_a_resumed_run_hides_its_replayed_steps(tmp_path):
    """Killed after a checkpoint and resumed: TensorBoard holds what the CSVs hold. Every
    checkpoint falls on an evaluation's step (1,000 each), whose events came before it and stay;
    the kill comes once episodes after the checkpoint are logged, which the resumed run plays again."""
    pytest.importorskip("tensorboard")
    out = tmp_path / "run"
    process = subprocess.Popen([sys.executable, "-m", "cli", "train", "maze", "--steps", "3000", *RUN, "--tensorboard",
                                "--checkpoint-every", "1000", "--out", str(out)],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)

    def after_the_checkpoint() -> bool:  # an episode's row past the first checkpoint (step 1,000)
        if not (out / "checkpoint.pt").exists():
            return False
        with open(out / "metrics.csv") as f:
            return any(line[:1].isdigit() and int(line.split(",")[0]) > 1000 for line in f if line.endswith("\n"))

    deadline = time.time() + 120
    while not after_the_checkpoint():
        assert process.poll() is None and time.time() < deadline, process.communicate()
        time.sleep(0.02)
    assert process.poll() is None  # killed for real, not after the end
    process.kill()
    process.communicate()
    assert man_("train", "--resume", out).exit_code == 0
    logged = scalars(out)
    assert {"train/return", "train/length", "train/success", "train/loss", "train/epsilon", "train/steps_per_s",
            "eval/mean_return", "eval/success_rate"} <= set(logged)
    with open(out / "metrics.csv") as f:
        rows = list(csv.DictReader(f))
    assert logged["train/return"] == [(int(r["step"]), pytest.approx(float(r["return"]))) for r in rows]
    assert logged["train/length"] == [(int(r["step"]), int(r["length"])) for r in rows]
    with open(out / "eval.csv") as f:
        evals = list(csv.DictReader(f))
    assert logged["eval/mean_return"] == [(int(r["step"]), pytest.approx(float(r["mean_return"]))) for r in evals]
