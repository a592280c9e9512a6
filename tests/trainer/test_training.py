"""Training: losses fall, a short run learns a small site, runs repeat exactly, checkpoints resume and refuse."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from trainer.checkpoint import CheckpointError
from trainer.config import load_config
from trainer.train import SwarmTrainer

TINY = str(Path(__file__).with_name("tiny.yaml"))
FAST = {"site": TINY, "hidden": 32, "batch_size": 32, "learning_starts": 256, "eval_every": 800,
        "checkpoint_every": 400, "eval_random_starts": 2, "threads": 1}


def test_short_run_learns_the_default_site(tmp_path: Path) -> None:
    # a quarter of the default budget, four swarms: most must finish, near the exact optimum (69 steps)
    cfg = load_config("maximum-fee0", env_steps=24_000, eval_every=2_000, checkpoint_every=24_000)
    results = SwarmTrainer(cfg, [0, 1, 2, 3], tmp_path / "run", quiet=True).run()
    steps = [s["test_steps"] for s in results["swarms"] if s["finished"]]
    assert len(steps) >= 3, results["swarms"]
    assert np.median(steps) <= 1.10 * 69
    rows = (tmp_path / "run" / "metrics.csv").read_text().splitlines()
    assert rows[0].startswith("env_steps,swarm,seed,episodes,learning_score")
    assert len(rows) == 1 + 4 * 12


def test_losses_fall_on_a_tiny_task(tmp_path: Path) -> None:
    cfg = load_config("maximum-fee0", env_steps=4_000, **FAST)
    tr = SwarmTrainer(cfg, [0], tmp_path / "run", quiet=True)
    for _ in range(200):
        tr._collect()
    tr.cfg = tr.cfg.model_copy(update={"learning_starts": 0})
    batch = tr.replay.sample(256, cfg.gamma, cfg.n_step, [np.random.default_rng(0)])
    first = tr.learner.update(batch)
    for _ in range(300):
        last = tr.learner.update(batch)  # the same batch: a fitting problem, the losses must fall
    assert last["critic_loss"][0] < 0.5 * first["critic_loss"][0]
    assert last["partner_loss"][0] < first["partner_loss"][0]
    assert last["actor_loss"][0] < first["actor_loss"][0]


def _metrics(path: Path) -> str:
    return (path / "metrics.csv").read_text()


def _strip_rate(text: str) -> list[str]:
    return [",".join(line.split(",")[:-1]) for line in text.splitlines()]  # steps_per_s is wall-clock


def test_same_seed_same_metrics(tmp_path: Path) -> None:
    cfg = load_config("maximum-fee0", env_steps=1_600, **FAST)
    a = SwarmTrainer(cfg, [3, 4], tmp_path / "a", quiet=True).run()
    b = SwarmTrainer(cfg, [3, 4], tmp_path / "b", quiet=True).run()
    assert a == b
    assert _strip_rate(_metrics(tmp_path / "a")) == _strip_rate(_metrics(tmp_path / "b"))


@pytest.mark.parametrize("algo", ["iddpg", "maddpg-central"])
def test_baseline_algorithms_train(tmp_path: Path, algo: str) -> None:
    cfg = load_config(algo, env_steps=1_200, **FAST)
    results = SwarmTrainer(cfg, [0, 1], tmp_path / algo, quiet=True).run()
    assert len(results["swarms"]) == 2


def _train_cmd(out: Path, steps: int) -> list[str]:
    sets = [f"--set={k}={v}" for k, v in {**FAST, "env_steps": steps}.items()]
    return [sys.executable, "-m", "tools", "train", "--config", "maximum-fee0", "--seeds", "2", "--out", str(out),
            "--quiet", "--json", *sets]


def test_resume_after_kill_matches_uninterrupted(tmp_path: Path) -> None:
    steps = 4_000
    full = subprocess.run(_train_cmd(tmp_path / "full", steps), capture_output=True, text=True, timeout=600)
    assert full.returncode == 0, full.stderr
    # start again, kill -9 once a checkpoint exists, then resume
    victim = subprocess.Popen(_train_cmd(tmp_path / "cut", steps), stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL)
    ckpt = tmp_path / "cut" / "checkpoint.pt"
    deadline = time.time() + 300
    while not ckpt.exists() and time.time() < deadline:
        time.sleep(0.05)
    time.sleep(0.3)
    os.kill(victim.pid, signal.SIGKILL)
    victim.wait()
    assert not (tmp_path / "cut" / "results.json").exists(), "the run finished before it could be killed"
    resumed = subprocess.run([*_train_cmd(tmp_path / "cut", steps), "--resume"], capture_output=True, text=True,
                             timeout=600)
    assert resumed.returncode == 0, resumed.stderr
    assert json.loads(resumed.stdout) == json.loads(full.stdout)
    assert _strip_rate(_metrics(tmp_path / "cut")) == _strip_rate(_metrics(tmp_path / "full"))


def test_ctrl_c_writes_a_checkpoint_that_resume_continues(tmp_path: Path) -> None:
    steps = 4_000
    cmd = [*_train_cmd(tmp_path / "cut", steps), f"--set=checkpoint_every={steps}"]  # no checkpoint but Ctrl-C's
    full = subprocess.run([*_train_cmd(tmp_path / "full", steps), f"--set=checkpoint_every={steps}"],
                          capture_output=True, text=True, timeout=600)
    assert full.returncode == 0, full.stderr
    victim = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 300
    while not (tmp_path / "cut" / "run.json").exists() and time.time() < deadline:
        time.sleep(0.05)
    time.sleep(1.0)  # inside the training loop
    victim.send_signal(signal.SIGINT)
    _, err = victim.communicate(timeout=120)
    assert victim.returncode == 130, err
    assert not (tmp_path / "cut" / "results.json").exists(), "the run finished before Ctrl-C"
    assert (tmp_path / "cut" / "checkpoint.pt").is_file()
    assert "--resume continues" in err and "interrupted" in err
    resumed = subprocess.run([*cmd, "--resume"], capture_output=True, text=True, timeout=600)
    assert resumed.returncode == 0, resumed.stderr
    assert json.loads(resumed.stdout) == json.loads(full.stdout)
    assert _strip_rate(_metrics(tmp_path / "cut")) == _strip_rate(_metrics(tmp_path / "full"))


def test_corrupt_or_mismatched_checkpoint_is_refused(tmp_path: Path) -> None:
    cfg = load_config("maximum-fee0", env_steps=800, **FAST)
    SwarmTrainer(cfg, [0], tmp_path / "run", quiet=True).run()
    other = cfg.model_copy(update={"fee": 0.6})
    with pytest.raises(CheckpointError, match="config_digest mismatch"):
        SwarmTrainer(other, [0], tmp_path / "run", quiet=True).run(resume=True)
    with pytest.raises(CheckpointError, match="seeds mismatch"):
        SwarmTrainer(cfg, [1], tmp_path / "run", quiet=True).run(resume=True)
    ckpt = tmp_path / "run" / "checkpoint.pt"
    ckpt.write_bytes(ckpt.read_bytes()[:1000])
    with pytest.raises(CheckpointError, match="corrupt checkpoint"):
        SwarmTrainer(cfg, [0], tmp_path / "run", quiet=True).run(resume=True)
    proc = subprocess.run([*_train_cmd(tmp_path / "run", 800), "--resume"], capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1
    assert "corrupt checkpoint" in proc.stderr and "--force" in proc.stderr  # it says what to do


def test_train_refuses_an_out_holding_a_run_unless_resume_or_force(tmp_path: Path) -> None:
    run = tmp_path / "run"
    run.mkdir()  # an empty directory is a fine --out; --resume there has nothing to continue: it says so
    first = subprocess.run([*_train_cmd(run, 400), "--resume"], capture_output=True, text=True, timeout=300)
    assert first.returncode == 0, first.stderr
    assert f"coophaul train: --resume: no checkpoint in {run}; starting from the beginning" in first.stderr.splitlines()
    files = {p.name: p.read_bytes() for p in run.iterdir()}
    assert {"run.json", "checkpoint.pt", "actors.pt"} <= set(files)
    for extra, needles in ((["--config", "iddpg"], ["already holds a run", "--resume to continue", "--force"]),
                           (["--resume", "--force"], ["--force: replaces the run", "pass one of them"])):
        proc = subprocess.run([*_train_cmd(run, 400), *extra], capture_output=True, text=True, timeout=120)
        lines = proc.stderr.splitlines()
        assert proc.returncode == 2 and len(lines) == 1, proc.stderr
        assert lines[0].startswith("coophaul train: error: ") and all(n in lines[0] for n in needles), lines[0]
        assert {p.name: p.read_bytes() for p in run.iterdir()} == files  # nothing replaced
    forced = subprocess.run([*_train_cmd(run, 400), "--config", "iddpg", "--force"], capture_output=True, text=True,
                            timeout=300)
    assert forced.returncode == 0, forced.stderr
    assert json.loads((run / "run.json").read_text())["config"]["algo"] == "iddpg"


REPO = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize(("args", "message"), [
    (["train", "--out", "F"], "--out: 'F' is not a directory"),
    (["train", "--out", "F/run"], "--out: 'F' is not a directory"),
    (["train", "--out", "run", "--seed-base", "-1"], "--seed-base: must be >= 0, got -1"),
    (["train", "--out", "run", "--config", "."], ".: is a directory, not a config file"),
    (["train", "--out", "run", "--set", "learning_starts=0", "--set", "batch_size=1"],
     "learning_starts: must be >= 17"),
    *[(["train", "--out", "run", "--set", f"{field}=.inf"], f"--set {field}: Input should be a finite number")
      for field in ("updates_per_step", "step_cost", "lr_actor", "grad_clip", "eps_ladder", "actor_temperature")],
    (["train", "--out", "run", "--set", "step_cost=.nan"], "--set step_cost: Input should be a finite number"),
    (["train", "--out", "run", "--set", "nosuch=1"], "error: --set nosuch=1: no such config field"),
    (["train", "--out", "run", "--resume", "--force"], "--force: replaces the run in --out, --resume continues it"),
    (["train", "--out", "run", "--dask", "bogus"], "--dask: expected tcp://HOST:PORT or 'local', got 'bogus'"),
    (["train", "--out", "run", "--dask", "tcp://127.0.0.1:1"], "--dask tcp://127.0.0.1:1: cannot reach"),
    (["train", "--out", "run", "--dask", "local", "--workers", "0"], "--workers: must be >= 1, got 0"),
    (["train", "--out", "run", "--workers", "0"], "--workers: only with --dask"),
    (["train", "--out", "run", "--workers", "3"], "--workers: only with --dask"),
    (["train", "--out", "run", "--dask", "local", "--tensorboard", "tb"], "--tensorboard: not with --dask"),
    (["reproduce", "--out", "F"], "--out: 'F' is not a directory"),
    (["reproduce", "--out", "rep", "--set", "bogus=1"], "error: --set bogus=1: no such config field"),
    (["reproduce", "--out", "rep", "--dask", "bogus"], "--dask: expected tcp://HOST:PORT or 'local', got 'bogus'"),
])
def test_bad_train_and_reproduce_options_are_refused_before_any_output(tmp_path: Path, args: list[str],
                                                                      message: str) -> None:
    (tmp_path / "F").write_text("x")
    proc = subprocess.run([sys.executable, "-m", "tools", *args, "--quiet"], cwd=tmp_path, capture_output=True,
                          text=True, timeout=120, env={**os.environ, "PYTHONPATH": str(REPO)})
    lines = proc.stderr.splitlines()
    assert proc.returncode == 2 and len(lines) == 1, proc.stderr
    assert lines[0].startswith(f"coophaul {args[0]}: error: ") and message in lines[0], lines[0]
    assert [p.name for p in tmp_path.iterdir()] == ["F"]  # no run directory created


def test_reproduce_refuses_a_non_empty_out_that_is_not_a_reproduction(tmp_path: Path) -> None:
    out = tmp_path / "notes"
    out.mkdir()
    (out / "todo.txt").write_text("mine\n")
    proc = subprocess.run([sys.executable, "-m", "tools", "reproduce", "--swarms", "1", "--only", "iddpg", "--out",
                           str(out), "--quiet"], cwd=tmp_path, capture_output=True, text=True, timeout=120,
                          env={**os.environ, "PYTHONPATH": str(REPO)})
    lines = proc.stderr.splitlines()
    assert proc.returncode == 2 and len(lines) == 1, proc.stderr
    assert "is not an empty directory, nor a reproduction" in lines[0] and "choose a new --out" in lines[0]
    assert [p.name for p in out.iterdir()] == ["todo.txt"] and (out / "todo.txt").read_text() == "mine\n"


@pytest.mark.parametrize("extra", [[], ["--force"], ["--resume"]])
def test_train_refuses_a_non_empty_out_that_is_not_a_run(tmp_path: Path, extra: list[str]) -> None:
    root = tmp_path / "truck"  # a flashed truck's root: never a run, never deleted by --force
    (root / "bundles" / "b1").mkdir(parents=True)
    (root / "current").symlink_to("bundles/b1")
    (root / "signing.pub").write_text("key")
    (root / "metrics.csv").write_text("not ours")  # a file a run has too: still not a run without run.json
    before = sorted(str(p.relative_to(root)) for p in root.rglob("*"))
    proc = subprocess.run([*_train_cmd(root, 400), *extra], capture_output=True, text=True, timeout=120)
    lines = proc.stderr.splitlines()
    assert proc.returncode == 2 and len(lines) == 1, proc.stderr
    assert lines[0].startswith("coophaul train: error: --out: ") and "not an empty directory" in lines[0], lines[0]
    assert sorted(str(p.relative_to(root)) for p in root.rglob("*")) == before
    assert (root / "metrics.csv").read_text() == "not ours"


def test_resume_does_not_mix_dask_and_in_process_runs(tmp_path: Path) -> None:
    # a --dask run keeps its checkpoints in groups/<k>/ (here one group, trained in-process as a worker does)
    dask_run = tmp_path / "dask-run"
    group = subprocess.run(_train_cmd(dask_run / "groups" / "0", 400), capture_output=True, text=True, timeout=300)
    assert group.returncode == 0, group.stderr
    plain_run = tmp_path / "plain-run"
    plain = subprocess.run(_train_cmd(plain_run, 400), capture_output=True, text=True, timeout=300)
    assert plain.returncode == 0, plain.stderr
    for run, extra, needles in ((dask_run, [], ["was trained with --dask", "pass --dask local"]),
                                (plain_run, ["--dask", "local"], ["was trained without --dask", "without --dask"])):
        before = {p: p.read_bytes() for p in run.rglob("*") if p.is_file()}
        proc = subprocess.run([*_train_cmd(run, 400), "--resume", *extra], capture_output=True, text=True,
                              timeout=120)
        lines = proc.stderr.splitlines()
        assert proc.returncode == 2 and len(lines) == 1, proc.stderr
        assert lines[0].startswith("coophaul train: error: --resume: ") and all(n in lines[0] for n in needles)
        assert {p: p.read_bytes() for p in run.rglob("*") if p.is_file()} == before  # nothing trained or written


def test_a_site_given_as_a_relative_path_is_found_from_any_directory(tmp_path: Path) -> None:
    (tmp_path / "sites").mkdir()
    (tmp_path / "sites" / "tb.yaml").write_text(Path(TINY).read_text())
    sets = [f"--set={k}={v}" for k, v in {**FAST, "env_steps": 400, "site": "sites/tb.yaml"}.items()]
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    train = subprocess.run([sys.executable, "-m", "tools", "train", "--out", "run", "--quiet", *sets], cwd=tmp_path,
                           capture_output=True, text=True, timeout=300, env=env)
    assert train.returncode == 0, train.stderr
    site = json.loads((tmp_path / "run" / "run.json").read_text())["config"]["site"]
    assert site == str((tmp_path / "sites" / "tb.yaml").resolve())
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    proc = subprocess.run([sys.executable, "-m", "tools", "evaluate", str(tmp_path / "run"), "--json"],
                          cwd=elsewhere, capture_output=True, text=True, timeout=300, env=env)
    assert proc.returncode == 0, proc.stderr
    assert load_config("maximum-fee0", site="default").site == "default"  # a shipped site stays a name


def test_reproduce_only_one_setup_says_what_was_not_compared_and_refuses_other_swarms(tmp_path: Path) -> None:
    sets = [f"--set={k}={v}" for k, v in {"env_steps": 400, "learning_starts": 256, "eval_every": 400,
                                             "eval_random_starts": 2, "hidden": 16}.items()]

    def reproduce(swarms: int, *extra: str) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, "-m", "tools", "reproduce", "--swarms", str(swarms), "--only", "iddpg",
                               "--out", str(tmp_path / "rp"), "--quiet", *sets, *extra], capture_output=True,
                              text=True, timeout=300)

    first = reproduce(1)
    assert first.returncode == 0, first.stderr
    report = (tmp_path / "rp" / "REPORT.md").read_text()
    section = report.split("## Where we agree with the study, and where not", 1)[1].split("Figures:", 1)[0]
    assert "- Not compared: no fee vs fee 1 with the maximum belief (not run here: maximum-fee0, maximum-fee1)." \
        in section, section
    files = {p: p.read_bytes() for p in (tmp_path / "rp").rglob("*") if p.is_file()}
    for swarms, extra, what in ((2, [], "other --swarms (seeds [0], this run [0, 1])"),
                                (1, ["--set=fee=0.5"], "another config (other --set")):
        proc = reproduce(swarms, *extra)
        lines = proc.stderr.splitlines()
        assert proc.returncode == 2 and len(lines) == 1, proc.stderr
        assert lines[0].startswith(f"coophaul reproduce: error: --out: {tmp_path / 'rp' / 'iddpg'} was trained with "
                                   f"{what}") and lines[0].endswith("or choose a new --out"), lines[0]
        assert {p: p.read_bytes() for p in (tmp_path / "rp").rglob("*") if p.is_file()} == files


def test_the_progress_line_fits_80_columns() -> None:
    import io

    from rich.console import Console

    from trainer.progress import TrainDisplay
    from trainer.train import Progress, TestResult

    buf = io.StringIO()
    console = Console(file=buf, width=80, force_terminal=True, color_system=None, legacy_windows=False)
    display = TrainDisplay(125_000, 64, console=console)
    widest = Progress(env_steps=10**6, episodes=np.full(64, 123_456), learning_scores=[[9999]] * 64)
    test = TestResult(np.full(64, 199), np.full(64, 1.0), np.full(64, 199.0))
    display.update(124_999, widest, test, 1_234_567.0)
    console.print(display._bar.get_renderable())
    lines = buf.getvalue().splitlines()
    status = TrainDisplay.status(widest, test, 1_234_567.0)
    assert len(status) <= 41
    assert len(lines) == 1 and status in lines[0] and len(lines[0]) <= 80, lines


def test_the_budget_scales_with_the_trucks(tmp_path: Path) -> None:
    cfg = load_config("maximum-fee0")
    assert [cfg.budget_factor(n) for n in (1, 2, 3, 4, 8)] == [1.0, 1.0, 2.25, 4.0, 16.0]
    assert cfg.model_copy(update={"budget_scale": "none"}).budget_factor(8) == 1.0
    pit = str(Path(__file__).parent / "sites" / "queue-pit-3.yaml")
    tr = SwarmTrainer(load_config("maximum-fee0", site=pit, env_steps=800, buffer_size=400), [0], tmp_path / "r",
                      quiet=True)
    assert (tr.env_steps, tr.iterations, tr.replay.t_cap) == (1800, 225, 112)  # 2.25x, E = 8 envs
