"""What bench/ computes that can be checked without timing: speed.py's FLOP count of one update,
gpu_check.py's comparison and device audit, and gpu_check.py run on the CPU."""

import importlib.util
import math
from pathlib import Path

import pytest
import torch

import man

spec = importlib.util.spec_from_file_location("bench_speed",
                                              Path(__file__).resolve().parent.parent / "bench" / "speed.py")
speed = importlib.util.module_from_spec(spec)
spec.loader.exec_module(speed)


def test_update_flops_by_hand():
    # MAN, obs 2, nvec (3, 3), hidden 4: stacked layers (2, 5, 4) and (2, 4, 3)
    agent = man.Agent(2, (3, 3), man.Config(hidden=(4,)))
    forward = 2 * 32 * (2 * 5 * 4 + 2 * 4 * 3)
    assert speed.update_flops(agent, 32) == 5 * forward
    # DQN, one head over 9 joint actions: layers (1, 2, 4) and (1, 4, 9); no greedy chain
    agent = man.Agent(2, (3, 3), man.Config(agent="dqn", hidden=(4,)))
    assert speed.update_flops(agent, 32) == 4 * 2 * 32 * (2 * 4 + 4 * 9)


gpu_spec = importlib.util.spec_from_file_location("gpu_check",
                                                  Path(__file__).resolve().parent.parent / "bench" / "gpu_check.py")
gpu_check = importlib.util.module_from_spec(gpu_spec)
gpu_spec.loader.exec_module(gpu_check)


def test_relative_difference_by_hand():
    a, b = torch.tensor([[2.0, -math.inf], [-4.0, 1.0]]), torch.tensor([[2.5, -math.inf], [-4.0, 1.0]])
    assert gpu_check.relative(a, b) == 0.5 / 4.0  # the largest gap over the largest |a|
    assert gpu_check.relative(torch.tensor([0.1]), torch.tensor([0.3])) == pytest.approx(0.2)  # over at least 1
    assert gpu_check.relative(a, torch.zeros(2, 2)) == math.inf  # -inf where the other is finite


def test_the_device_audit_sorts_host_ops_from_copies_to_the_device():
    # the meta device stands in for a GPU: its tensors are not on the host
    with gpu_check.DeviceAudit() as audit:
        x = torch.ones(3).to("meta")  # made on the host, then one copy to the device
        torch.empty(3, device="meta").copy_(torch.zeros(3))  # copy_(dst, src): a second one
        (x * 2 + 1).sum()  # on the device
        torch.arange(4) * 3  # on the host: arange and mul
        torch.scalar_tensor(2.0)  # a number wrapped for a device op: not counted
    assert audit.to_device == 2 and audit.to_host == 0
    assert audit.host_ops == {"aten.ones.default": 1, "aten.zeros.default": 1, "aten.arange.default": 1,
                              "aten.mul.Tensor": 1}


def test_the_gpu_check_runs_on_the_cpu_and_without_a_gpu_exits_2(capsys):
    assert gpu_check.main(["--device", "cpu", "--envs", "maze", "--agents", "man,ddqn", "--steps", "100",
                           "--no-throughput"]) == 0
    out = capsys.readouterr().out
    assert "command line (man train on cpu, man eval on the CPU, resume on cpu): ok" in out
    assert out.count("maze") >= 2 and "all checks passed" in out
    if not torch.cuda.is_available():
        assert gpu_check.main(["--device", "cuda"]) == 2
        assert "torch sees no CUDA device" in capsys.readouterr().out


def test_the_gpu_check_reports_a_part_that_raises_and_goes_on(capsys, monkeypatch):
    def broken(*args):
        raise RuntimeError("CUDA error: an illegal memory access was encountered\nsecond line")

    monkeypatch.setattr(gpu_check, "training", broken)
    assert gpu_check.main(["--device", "cpu", "--envs", "maze,nowhere", "--agents", "man", "--no-cli"]) == 1
    out = capsys.readouterr().out
    assert "FAILED maze man: raised RuntimeError at gpu_check.py:" in out
    assert "an illegal memory access was encountered" in out and "second line" not in out
    assert "FAILED nowhere man: raised ValueError at gpu_check.py:" in out and "2 checks failed" in out


sb3_spec = importlib.util.spec_from_file_location("sb3_maze",
                                                  Path(__file__).resolve().parent.parent / "bench" / "sb3_maze.py")
sb3_maze = importlib.util.module_from_spec(sb3_spec)
sb3_spec.loader.exec_module(sb3_maze)


def test_sb3_is_set_up_as_man_train_maze_runs():
    """man train maze: 128-128, lr 1e-4, batch 32, γ 0.5, τ 0.005 every step, 1,000 random steps,
    then ε from 1 to 0.1 over 10,000 steps: SB3 decays from step 0, so over 11,000 of 60,000."""
    settings = sb3_maze.sb3_settings(60_000)
    assert settings["exploration_fraction"] == pytest.approx(11_000 / 60_000)
    assert (settings["exploration_initial_eps"], settings["exploration_final_eps"]) == (1.0, 0.1)
    assert settings["policy_kwargs"] == {"net_arch": [128, 128]}
    assert (settings["learning_rate"], settings["batch_size"], settings["gamma"], settings["tau"]) == (1e-4, 32, 0.5,
                                                                                                      0.005)
    assert (settings["learning_starts"], settings["train_freq"], settings["gradient_steps"],
            settings["target_update_interval"]) == (1_000, 1, 1, 1)


bins_spec = importlib.util.spec_from_file_location("bins", Path(__file__).resolve().parent.parent / "bench" / "bins.py")
bins = importlib.util.module_from_spec(bins_spec)
bins_spec.loader.exec_module(bins)


def test_the_bins_bench_counts_the_stacked_heads_by_hand():
    """HalfCheetah (26 observations, 6 joints) at 3 bins: every head padded to u^6's width 26 + 5·3
    = 41, then 128, 128 and 3 outputs: 6·(41·128 + 128 + 128·128 + 128 + 128·3 + 3) parameters."""
    row = bins.measure("HalfCheetahBulletEnv-v0", 3, "man", seconds=0.05)
    assert (row["joint_actions"], row["enriched_width"]) == (729, 41)
    assert row["stored_parameters"] == 6 * (41 * 128 + 128 + 128 * 128 + 128 + 128 * 3 + 3)
    assert row["first_layer"] == row["predicted"] == 6 * 41 * 128 and row["features"] == 26
    assert row["training_mb"] == round(5 * 4 * row["stored_parameters"] / 1e6, 1)
    shared = bins.measure("HalfCheetahBulletEnv-v0", 3, "branch", seconds=0.05)  # one torso 26 -> 128 for all
    assert shared["first_layer"] == shared["predicted"] == 26 * 128
    assert "more than" in bins.measure("HalfCheetahBulletEnv-v0", 21, "dqn", seconds=0.05)["note"]


table_spec = importlib.util.spec_from_file_location("locomotion_table", Path(__file__).resolve().parent.parent / "bench"
                                                    / "locomotion_table.py")
locomotion_table = importlib.util.module_from_spec(table_spec)
table_spec.loader.exec_module(locomotion_table)


def test_man_s_controls_are_groups_of_their_own(tmp_path, capsys):
    """MAN runs of dog-stand in one folder: plain, with --shared-torso, with --target branch as well,
    and with the code reading: three groups of one run each, each with its own average over its
    evaluations (20, 40, 60; any two averaged together would not be), and the code run left out
    (no group of the table), saying so."""
    import json

    for name, shared, target, returns in (("man", False, "paper", (10, 30)), ("man-torso", True, "paper", (30, 50)),
                                          ("man-torso-branch", True, "branch", (50, 70)),
                                          ("man-code", False, "code", (70, 90))):
        run = tmp_path / name
        run.mkdir()
        (run / "config.json").write_text(json.dumps({
            "env_kwargs": {"env": "dm_control/dog-stand-v0", "bins": 3}, "agent": "man", "shared_torso": shared,
            "target": target, "action_space": "MultiDiscrete([3 3 3])"}))
        (run / "summary.json").write_text(json.dumps({"steps": 20_000, "wall_s": 100.0}))
        (run / "eval.csv").write_text("step,mean_return\n10000,%d\n20000,%d\n" % returns)
    groups = locomotion_table.our_runs([tmp_path])
    assert {agent: [(run["all_evals"], run["joints"]) for run in runs] for (_, _, agent), runs in groups.items()} == {
        "man": [(20, 3)], "man_shared_torso": [(40, 3)], "man_shared_torso_branch_target": [(60, 3)]}
    assert "man-code: man_code_target is no group of the table, left out" in capsys.readouterr().out


def test_the_joints_table_gives_man_less_branch_and_no_spread_of_one_seed(tmp_path):
    """At 300k: walker (6 joints) MAN 900 ± 30 and branch 860 ± 40 over 3 seeds, so +40 with a spread
    of sqrt(30² + 40²) = 50; quadruped (12) one seed each, 254 and 236: +18 and no spread. Over every
    evaluation, the runs' own averages: walker MAN 500, 600, 700 (600 ± 100), branch 540, 560, 580
    (560 ± 20), so +40 with a spread of sqrt(100² + 20²) = 102.0; quadruped 190 and 120: +70."""
    import csv

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    def group(mean, std, joints, all_evals):
        return {"curve": {100_000: (0.0, 0.0), 300_000: (mean, std)},
                "runs": [{"joints": joints, "all_evals": x} for x in all_evals]}

    ours = {("dm_control/walker-walk-v0", 3, "man"): group(900.0, 30.0, 6, [500.0, 600.0, 700.0]),
            ("dm_control/walker-walk-v0", 3, "branch"): group(860.0, 40.0, 6, [540.0, 560.0, 580.0]),
            ("dm_control/quadruped-walk-v0", 3, "man"): group(254.0, 0.0, 12, [190.0]),
            ("dm_control/quadruped-walk-v0", 3, "branch"): group(236.0, 0.0, 12, [120.0]),
            ("HopperBulletEnv-v0", 5, "man"): group(995.0, 644.0, 3, [1.0, 2.0, 3.0])}  # not dm_control's ladder
    locomotion_table.joints_table(ours, tmp_path, plt)
    with open(tmp_path / "joints.csv") as f:
        rows = list(csv.DictReader(f))
    assert [(r["joints"], r["man_mean"], r["man_std"], r["man_minus_branch"], r["spread"]) for r in rows] == [
        ("6", "900.0", "30.0", "40.0", "50.0"), ("12", "254.0", "", "18.0", "")]
    assert [(r["man_all_mean"], r["man_all_std"], r["branch_all_mean"], r["man_minus_branch_all"], r["spread_all"])
            for r in rows] == [("600.0", "100.0", "560.0", "40.0", "102.0"), ("190.0", "", "120.0", "70.0", "")]
    assert (tmp_path / "joints.png").exists()
