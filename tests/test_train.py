"""SSP-Pose training (scripts/train.py, ssp_pose.train): it learns on generated frames, resumes
bit-identically, runs DDP with two gloo processes with identical replicas, mixes two roots at a
ratio, and rejects bad input with clear errors.

The frames come from the real generator (2 scenes x 3 frames, 160 x 120) once per module. Runs use
configs/tiny.yaml with CLI overrides only (fewer points, a 256-point prior, a short schedule) and
one torch thread (the CPU is shared; more threads only contend).
"""
from __future__ import annotations

import copy
import csv
import json
import math
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from ssp_pose.data.dataset import MixedSampler, PoseDataset, collate
from simdata.prior import load_prior
from ssp_pose.model import SSPPose
from ssp_pose.train import EpochBatchSampler, build_optimizer, load_config, subsample_prior
from _scripts import generate_frames, load_script, one_torch_thread  # noqa: E402,F401

REPO = Path(__file__).resolve().parents[1]
train_cli = load_script("train", "scripts_train")

TINY = REPO / "configs" / "tiny.yaml"
# Small enough for ~0.3 s a step on one core: 128 observed points, 256 prior points.
SMALL = ["model.n_points=128", "model.n_prior_points=256"]

# one_torch_thread (autouse, module scope): also the module-scoped runs below use it (bit-identity
# needs the same threads).


@pytest.fixture(scope="module")
def data_root(tmp_path_factory) -> Path:
    return generate_frames(tmp_path_factory.mktemp("frames"), "train", scenes=2, frames=3, seed=0)


def cli(*args) -> int:
    return train_cli.main([str(a) for a in args])


def sets(*overrides) -> list[str]:
    return [x for o in list(SMALL) + list(overrides) for x in ("--set", o)]


def read_log(run: Path) -> list[dict[str, float]]:
    with open(run / "log.csv", newline="") as f:
        return [{k: float(v) if v != "" else math.nan for k, v in row.items()} for row in csv.DictReader(f)]


def rotation_errors_deg(R_pred: np.ndarray, R_gt: np.ndarray, rotational: np.ndarray) -> np.ndarray:
    """Geodesic angle; for rotationally symmetric samples the angle between the y axes."""
    cos_full = (np.einsum("bij,bij->b", R_pred, R_gt) - 1.0) / 2.0
    cos_y = np.einsum("bi,bi->b", R_pred[:, :, 1], R_gt[:, :, 1])
    return np.degrees(np.arccos(np.clip(np.where(rotational, cos_y, cos_full), -1.0, 1.0)))


def eval_rotation_error(model: SSPPose, batch: dict) -> float:
    model.eval()
    rotational = batch["sym_type"] == 1
    with torch.no_grad():
        out = model.forward_pose(batch["points"], batch["category"], rotational)
    return float(rotation_errors_deg(out["R"].double().numpy(), batch["R"].double().numpy(),
                                     rotational.numpy()).mean())


# --------------------------------------------------------------------------------------------
def test_tiny_learns(data_root, tmp_path):
    steps = 100
    overrides = ["train.epochs=1", f"train.steps_per_epoch={steps}", "train.lr=2e-3"]
    run = tmp_path / "run"
    assert cli("--config", TINY, "--data", data_root, "--out", run, "--no-augment", "--no-progress",
               "--log-every", 10, *sets(*overrides)) == 0

    cfg = load_config(TINY, SMALL + overrides)
    ds = PoseDataset(data_root, n_points=cfg.model.n_points,
                     prior=subsample_prior(load_prior(), cfg.model.n_prior_points))
    batch = collate([ds[i] for i in range(len(ds))])
    torch.manual_seed(cfg.train.seed)  # the trainer's initialisation
    err_init = eval_rotation_error(SSPPose(cfg), batch)

    final = torch.load(run / "final.pt", weights_only=True)  # plain data: loads without pickled code
    assert final["step"] == steps and set(final) >= {"config", "model", "step"}
    trained = SSPPose(load_config(TINY, SMALL + overrides))
    trained.load_state_dict(final["model"])
    err_final = eval_rotation_error(trained, batch)
    print(f"mean rotation error on the training set: {err_init:.1f} deg at init -> {err_final:.1f} deg")
    assert err_init > 40.0  # an untrained network is far off
    assert err_final < 0.7 * err_init, (err_init, err_final)

    log = read_log(run)
    assert [r["step"] for r in log] == list(range(10, steps + 1, 10))
    assert log[-1]["total"] < 0.8 * log[0]["total"]
    assert log[-1]["L_pose"] < 0.8 * log[0]["L_pose"]
    # Every term of the loss is logged; the schedule is flat, then annealed from 72 % on.
    assert {"pose_rot_y", "sp_coord", "L_SP", "L_mask", "L_recon", "L_con", "grad_norm", "lr"} <= set(log[0])
    for r in log:  # a row's lr is that of its last step, s - 1 (0-based)
        s = r["step"] - 1
        factor = 1.0 if s < 72 else 0.5 * (1.0 + math.cos(math.pi * (s - 72) / (steps - 72)))
        assert r["lr"] == pytest.approx(2e-3 * factor, rel=1e-9, abs=1e-15), r["step"]
    assert log[0]["lr"] == pytest.approx(2e-3) and log[-1]["lr"] < 1e-5
    # The run's config is saved and reads back to the same Config.
    saved = load_config(run / "config.yaml")
    assert saved.to_dict() == cfg.to_dict() == final["config"]


@pytest.fixture(scope="module")
def straight_run(data_root, tmp_path_factory):
    """8 steps straight, with dropout (torch RNG) and epochs of 3 steps (crossing epochs)."""
    run = tmp_path_factory.mktemp("straight") / "run"
    args = ["--config", TINY, "--data", data_root, "--no-progress", "--log-every", 1,
            *sets("model.dropout=0.2", "train.steps_per_epoch=3", "train.epochs=4")]
    assert cli(*args, "--out", run, "--max-steps", 8) == 0
    return run, args


def test_resume_is_bit_identical(straight_run, tmp_path):
    run_a, args = straight_run
    run_b = tmp_path / "run"
    # 4 steps: mid-epoch (epoch 1, batch 1) and before Lookahead's sync at step 6.
    assert cli(*args, "--out", run_b, "--max-steps", 4) == 0
    ckpt = torch.load(run_b / "last.pt", weights_only=False)
    assert (ckpt["step"], ckpt["epoch"], ckpt["batch_in_epoch"]) == (4, 1, 1)
    assert cli(*args, "--out", run_b, "--max-steps", 8, "--resume") == 0
    a = torch.load(run_a / "final.pt", weights_only=False)
    b = torch.load(run_b / "final.pt", weights_only=False)
    assert a["step"] == b["step"] == 8
    assert a["model"].keys() == b["model"].keys()
    for k in a["model"]:
        assert torch.equal(a["model"][k], b["model"][k]), k
    la, lb = torch.load(run_a / "last.pt", weights_only=False), torch.load(run_b / "last.pt", weights_only=False)
    sa, sb = la["optimizer"]["state"], lb["optimizer"]["state"]
    assert sa.keys() == sb.keys() and all(
        torch.equal(sa[i]["slow_buffer"], sb[i]["slow_buffer"]) for i in sa)  # Lookahead state
    # The loss log continues seamlessly (timing column aside).
    drop = lambda rows: [{k: v for k, v in r.items() if k != "samples_per_s"} for r in rows]  # noqa: E731
    assert drop(read_log(run_a)) == drop(read_log(run_b))


def test_a_runs_files_load_as_documented(straight_run, tmp_path, capsys):
    """last.pt loads with weights_only (its RNG states in plain types), so --init takes it as the
    docs say; every run folder has curves.png, validation or not; a corrupt last.pt on --resume
    is one line naming it."""
    run_a, args = straight_run
    assert (run_a / "curves.png").stat().st_size > 0  # no --val-data in this run
    last = torch.load(run_a / "last.pt", weights_only=True)
    assert last["step"] == 8
    assert cli(*args, "--out", tmp_path / "warm", "--init", run_a / "last.pt", "--max-steps", 1) == 0
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "last.pt").write_bytes((run_a / "last.pt").read_bytes()[:100])  # truncated
    capsys.readouterr()
    assert cli(*args, "--out", broken, "--max-steps", 8, "--resume") == 2
    err = capsys.readouterr().err
    assert f"--resume {broken / 'last.pt'}: not a readable checkpoint" in err and err.count("\n") == 1, err


def test_resume_needs_the_rng_state(straight_run, tmp_path):
    """Control for the test above: the same resume with another torch RNG state in the
    checkpoint (dropout, random pooling) does not reproduce the straight run."""
    run_a, args = straight_run
    run_c = tmp_path / "run"
    assert cli(*args, "--out", run_c, "--max-steps", 4) == 0
    ckpt = torch.load(run_c / "last.pt", weights_only=False)
    ckpt["rng"][0]["torch"] = torch.Generator().manual_seed(123).get_state()
    torch.save(ckpt, run_c / "last.pt")
    assert cli(*args, "--out", run_c, "--max-steps", 8, "--resume") == 0
    a = torch.load(run_a / "final.pt", weights_only=False)["model"]
    c = torch.load(run_c / "final.pt", weights_only=False)["model"]
    assert not all(torch.equal(a[k], c[k]) for k in a)


def test_sigterm_checkpoints_and_resumes(straight_run, tmp_path):
    """SIGTERM mid-run: the step in flight completes, last.pt is written, the process exits;
    --resume then ends bit-identical to the straight run."""
    run_a, args = straight_run
    run = tmp_path / "run"
    cmd = [sys.executable, str(REPO / "scripts" / "train.py"), *map(str, args), "--threads", "1",
           "--out", str(run), "--max-steps", "8"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None:
        if (run / "log.csv").is_file() and len((run / "log.csv").read_text().splitlines()) >= 3:
            break
        time.sleep(0.05)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    ckpt = torch.load(run / "last.pt", weights_only=False)
    if proc.returncode != 0:  # stopped early (the usual case)
        assert proc.returncode == 130 and "stopped by signal SIGTERM" in err, err
        assert 2 <= ckpt["step"] < 8 and not (run / "final.pt").exists()
        assert [r["step"] for r in read_log(run)] == list(range(1, ckpt["step"] + 1))
        assert cli(*args, "--out", run, "--max-steps", 8, "--resume") == 0
    a = torch.load(run_a / "final.pt", weights_only=False)["model"]
    b = torch.load(run / "final.pt", weights_only=False)["model"]
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_sigterm_to_the_process_group_with_loader_workers_still_checkpoints(straight_run, tmp_path):
    """``kill -- -PGID`` also reaches the DataLoader workers: they ignore it, so the training
    process finishes its step and writes last.pt instead of failing on a killed worker."""
    run_a, args = straight_run
    run = tmp_path / "run"
    cmd = [sys.executable, str(REPO / "scripts" / "train.py"), *map(str, args), "--threads", "1",
           "--num-workers", "1", "--out", str(run), "--max-steps", "8"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None:
        if (run / "log.csv").is_file() and len((run / "log.csv").read_text().splitlines()) >= 3:
            break
        time.sleep(0.05)
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    assert "killed by signal" not in err, err
    if proc.returncode != 0:
        assert proc.returncode == 130 and "stopped by signal SIGTERM" in err, err
        ckpt = torch.load(run / "last.pt", weights_only=False)
        assert 2 <= ckpt["step"] < 8
        assert cli(*args, "--num-workers", 1, "--out", run, "--max-steps", 8, "--resume") == 0
    a = torch.load(run_a / "final.pt", weights_only=False)["model"]
    b = torch.load(run / "final.pt", weights_only=False)["model"]
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_ddp_two_gloo_processes(data_root, tmp_path):
    """torchrun with 2 CPU processes: both replicas end identical, rank 0 alone writes."""
    spy = tmp_path / "spy_train.py"
    spy.write_text(textwrap.dedent(f"""
        import os, runpy, sys, torch
        import ssp_pose.train as T
        real = T.train
        def train(cfg, options):
            res = real(cfg, options)
            torch.save(res.model.state_dict(), os.path.join({str(tmp_path)!r}, f"rank{{os.environ['RANK']}}.pt"))
            return res
        T.train = train
        sys.argv = [{str(REPO / 'scripts' / 'train.py')!r}] + sys.argv[1:]
        runpy.run_path(sys.argv[0], run_name="__main__")
    """))
    run = tmp_path / "run"
    env = dict(os.environ, OMP_NUM_THREADS="1")
    proc = subprocess.run(
        [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2", str(spy),
         "--config", str(TINY), "--data", str(data_root), "--out", str(run), "--max-steps", "3",
         "--no-progress", "--log-every", "1", "--device", "cpu", *sets("model.dropout=0.2")],
        env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    r0 = torch.load(tmp_path / "rank0.pt")
    r1 = torch.load(tmp_path / "rank1.pt")
    final = torch.load(run / "final.pt", weights_only=False)
    for k in r0:
        assert torch.equal(r0[k], r1[k]), k
        assert torch.equal(r0[k], final["model"][k]), k
    torch.manual_seed(0)
    init = SSPPose(load_config(TINY, SMALL + ["model.dropout=0.2"])).state_dict()
    assert any(not torch.equal(init[k], r0[k]) for k in init)  # it trained
    assert [r["step"] for r in read_log(run)] == [1, 2, 3]  # one writer
    ckpt = torch.load(run / "last.pt", weights_only=False)
    assert ckpt["world_size"] == 2 and len(ckpt["rng"]) == 2
    assert not torch.equal(ckpt["rng"][0]["torch"], ckpt["rng"][1]["torch"])  # own dropout streams
    assert proc.stdout.count("done: step 3") == 1  # only rank 0 prints


def test_ranger_descends_from_the_first_step():
    """The optimiser of train.optimizer 'ranger' lowers a quadratic on each of its first 5
    steps, those before RAdam's rectification applies (see build_optimizer); Lookahead's pull
    back to the slow weights at step 6 may raise it again, so only those are checked."""
    cfg = load_config(TINY)
    p = torch.nn.Parameter(torch.tensor([1.0, -2.0, 0.5]))
    opt = build_optimizer(torch.nn.ParameterList([p]), cfg.train)
    assert type(opt).__name__ == "Ranger"
    losses = []
    for _ in range(5):
        opt.zero_grad()
        loss = (p ** 2).sum()
        loss.backward()
        opt.step()
        losses.append(float((p.detach() ** 2).sum()))
    assert all(b < a for a, b in zip([5.25] + losses[:5], losses[:5])), losses


def test_batches_shard_and_mix():
    """Each process takes every W-th entry of the global batch; the mix holds the ratio."""
    sampler = MixedSampler([30, 7], (3, 1), num_samples=4 * 8, seed=5)
    sampler.set_epoch(2)
    whole = list(EpochBatchSampler(sampler, 8, 4))
    assert [len(b) for b in whole] == [8] * 4
    shards = [list(EpochBatchSampler(sampler, 8, 4, start=1, rank=r, world_size=2)) for r in range(2)]
    for s in range(1, 4):
        a, b = shards[0][s - 1], shards[1][s - 1]
        assert a == whole[s][0::2] and b == whole[s][1::2]
    flat = np.concatenate(whole)
    assert np.sum(flat >= 30) == 8  # 1 in 4 from the second dataset
    with pytest.raises(ValueError, match="batch_size 8 is not divisible"):
        EpochBatchSampler(sampler, 8, 4, world_size=3)


def test_two_roots_mixed(data_root, tmp_path):
    run = tmp_path / "run"
    assert cli("--config", TINY, "--data", data_root, "--data", data_root, "--real-source", "CAMERA",
               "--ratio", "3:1", "--out", run, "--max-steps", 1, "--no-progress", *sets()) == 0
    meta = json.loads((run / "run.json").read_text())
    assert meta["ratio"] == [3, 1] and len(meta["data"]) == 2 and meta["real_source"] == "CAMERA"
    assert (run / "final.pt").is_file() and (run / "last.pt").is_file()


def test_init_warm_starts_from_a_checkpoint(straight_run, tmp_path, capsys):
    """--init loads a run's weights into a fresh schedule: one warm step lands next to the old
    weights (far nearer than a fresh initialisation); a checkpoint of another model config is refused."""
    run_a, args = straight_run
    run_b = tmp_path / "warm"
    assert cli(*args, "--out", run_b, "--init", run_a / "final.pt", "--max-steps", 1) == 0
    a = torch.load(run_a / "final.pt", weights_only=False)["model"]
    b = torch.load(run_b / "final.pt", weights_only=False)
    assert b["step"] == 1 and a.keys() == b["model"].keys()
    assert json.loads((run_b / "run.json").read_text())["init"] == str((run_a / "final.pt").resolve())
    torch.manual_seed(0)
    fresh = SSPPose(load_config(run_a / "config.yaml")).state_dict()
    dist = lambda m: sum(float((m[k].float() - a[k].float()).norm()) for k in a if a[k].is_floating_point())  # noqa: E731
    assert 0 < dist(b["model"]) < 0.1 * dist(fresh)
    capsys.readouterr()
    assert cli(*args, "--out", tmp_path / "x", "--init", run_a / "final.pt", "--set", "model.support_num=5") == 2
    msg = capsys.readouterr().err
    assert "--init" in msg and "model config differs" in msg and "support_num" in msg
    # what shapes no parameter may change in a warm start: more observed points, other dropout
    assert cli(*args, "--out", tmp_path / "more_points", "--init", run_a / "final.pt", "--max-steps", 1,
               "--set", "model.n_points=256", "--set", "model.dropout=0.3") == 0
    assert cli(*args, "--out", tmp_path / "y", "--init", tmp_path / "none.pt") == 2
    assert "no such checkpoint file" in capsys.readouterr().err
    # a checkpoint holding a removed option at its no-op value warm-starts a run; switched on, it is refused
    old = torch.load(run_a / "final.pt", weights_only=False)
    old["config"]["model"]["axis_sign"] = False
    old["config"]["loss"]["axis_sign_wt"] = 0.5
    torch.save(old, tmp_path / "older.pt")
    assert cli(*args, "--out", tmp_path / "plain", "--init", tmp_path / "older.pt", "--max-steps", 1) == 0
    old["config"]["model"]["axis_sign"] = True
    torch.save(old, tmp_path / "signed.pt")
    capsys.readouterr()
    assert cli(*args, "--out", tmp_path / "signed", "--init", tmp_path / "signed.pt", "--max-steps", 1) == 2
    assert "model.axis_sign: True: this option was removed" in capsys.readouterr().err


def test_bad_input(data_root, tmp_path, capsys, straight_run):
    base = ["--config", TINY, "--out", tmp_path / "run", "--no-progress"]

    def err(*args) -> str:
        assert cli(*args) == 2
        return capsys.readouterr().err

    assert "--data /no/such/dir: not a directory" in err(*base, "--data", "/no/such/dir")
    assert "CAMERA/train_list.txt" in err(*base, "--data", tmp_path)
    assert "--ratio '3-1'" in err(*base, "--data", data_root, "--data", data_root, "--ratio", "3-1")
    assert "--ratio '3:0'" in err(*base, "--data", data_root, "--data", data_root, "--ratio", "3:0")
    assert "one per --data" in err(*base, "--data", data_root, "--ratio", "3:1")
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: bad\ntrain:\n  batch_sise: 8\n")
    msg = err("--config", bad, "--data", data_root, "--out", tmp_path / "run")
    assert str(bad) in msg and "unknown key(s) ['batch_sise']" in msg
    bad.write_text("train:\n  lr: 1e-3\n")  # YAML 1.1: a string
    msg = err("--config", bad, "--data", data_root, "--out", tmp_path / "run")
    assert "train.lr must be a number" in msg and "'1e-3'" in msg and "write 1.0e-3" in msg
    assert "unknown key(s) ['widht']" in err(*base, "--data", data_root, "--set", "model.widht=3")
    assert "--config /no/such.yaml: file not found" in err("--config", "/no/such.yaml", "--data", data_root,
                                                           "--out", tmp_path / "run")
    assert "does not exist" in err(*base, "--data", data_root, "--resume")
    run, args = straight_run
    assert "holds a checkpoint" in err(*args, "--out", run)
    msg = err(*args, "--out", run, "--resume", "--set", "train.lr=0.5")
    assert "config differs" in msg and "train.lr" in msg
    assert "depth" in err(*args, "--out", run, "--resume", "--depth", "mixed")  # a data option
    assert "rotation_deg" in err(*args, "--out", run, "--resume", "--rotation-deg", "45")  # and the turn
    assert "--rotation-deg must be a number in [0.0, 180.0], got -5.0" in err(*base, "--data", data_root,
                                                                            "--rotation-deg", "-5")
    assert not (tmp_path / "run").exists()  # nothing written on bad input


def test_ship_model_card_covers_warm_restarts(straight_run, data_root, tmp_path):
    """ship_model.py on a warm-restarted run: fp16 checkpoint the Predictor loads, and a model card
    that counts both stages' steps and time."""
    run_a, args = straight_run
    run_b = tmp_path / "warm"
    assert cli(*args, "--out", run_b, "--init", run_a / "final.pt", "--max-steps", 2, "--rotation-deg", 30) == 0
    ev = tmp_path / "eval"
    subprocess.run([sys.executable, str(REPO / "scripts" / "eval.py"), "--checkpoint", str(run_b / "final.pt"),
                    "--data", str(data_root), "--split", "train", "--out", str(ev), "--overlays", "0",
                    "--threads", "1"], check=True, capture_output=True)
    out = tmp_path / "ship"
    subprocess.run([sys.executable, str(REPO / "scripts" / "ship_model.py"), "--run", str(run_b), "--data",
                    str(data_root), "--eval", str(ev), "--out", str(out)], check=True, capture_output=True)
    card = (out / "MODEL_CARD.md").read_text()
    assert "in 2 stages" in card and "- steps: 10 in all, 80 samples" in card, card
    assert f"`{run_a.name}` 8 steps at 128 points, seed 0" in card and "`warm` 2 steps at 128 points, seed 0" in card
    assert "`warm` 2 steps at 128 points, seed 0, turns up to 30 deg" in card  # a non-default augmentation
    assert f"`{run_a.name}` 8 steps at 128 points, seed 0, turns" not in card
    from ssp_pose.infer import Predictor

    pred = Predictor.from_checkpoint(out / "ssp_pose_d_cpu.pt")
    assert pred is not None
    # the shipped file carries its history: a warm start from it is a third stage on the next card
    shipped = torch.load(out / "ssp_pose_d_cpu.pt", weights_only=True)
    assert [h["steps"] for h in shipped["history"]] == [8, 2]
    run_c = tmp_path / "from_shipped"
    assert cli(*args, "--out", run_c, "--init", out / "ssp_pose_d_cpu.pt", "--max-steps", 1) == 0
    out2 = tmp_path / "ship2"
    subprocess.run([sys.executable, str(REPO / "scripts" / "ship_model.py"), "--run", str(run_c), "--data",
                    str(data_root), "--eval", str(ev), "--out", str(out2), "--previous-eval", str(ev)],
                   check=True, capture_output=True)
    card = (out2 / "MODEL_CARD.md").read_text()
    assert "in 3 stages" in card and "- steps: 11 in all" in card and "previous shipped model" in card
    # shipped into the very file it started from, then shipped again: its stage is counted once
    for _ in range(2):
        subprocess.run([sys.executable, str(REPO / "scripts" / "ship_model.py"), "--run", str(run_c), "--data",
                        str(data_root), "--eval", str(ev), "--out", str(out)], check=True, capture_output=True)
    assert [h["run"] for h in torch.load(out / "ssp_pose_d_cpu.pt", weights_only=True)["history"]] == \
        [run_a.name, "warm", "from_shipped"]
    assert "in 3 stages" in (out / "MODEL_CARD.md").read_text()
    # a bad --previous-eval or --eval is refused before anything is written: the shipped file and
    # its card stay as they were
    before = {f.name: f.read_bytes() for f in out.iterdir()}
    results_only = tmp_path / "results_only"
    results_only.mkdir()
    (results_only / "metrics.json").write_text('{"mean": {}}')  # as eval.py --results writes it: no "data"
    for extra, needle in ((["--previous-eval", str(tmp_path / "nonexistent")], "--previous-eval"),
                          (["--eval", str(results_only)], "--eval")):
        args_ = ["--run", str(run_a), "--data", str(data_root), "--eval", str(ev), "--out", str(out), *extra]
        r = subprocess.run([sys.executable, str(REPO / "scripts" / "ship_model.py"), *args_],
                           capture_output=True, text=True)
        assert r.returncode != 0 and needle in r.stderr and "Traceback" not in r.stderr, r.stderr
        assert {f.name: f.read_bytes() for f in out.iterdir()} == before


def _bn_reference(model: SSPPose, batches: list[dict]) -> dict[tuple[str, bool], tuple[torch.Tensor, torch.Tensor]]:
    """Every batch norm's input statistics in a forward with batch statistics, per (module,
    prior stream): per channel, the mean over calls of each call's mean and unbiased variance
    (what ``momentum=None`` averages), dropout off."""
    from ssp_pose.heads import PointBatchNorm

    calls: dict[tuple[str, bool], list[torch.Tensor]] = {}
    hooks = []
    for name, m in model.named_modules():
        if isinstance(m, torch.nn.BatchNorm1d):
            def hook(mod, args, kwargs, name=name):
                x = args[0]
                c = mod.num_features
                rows = x.reshape(-1, c) if isinstance(mod, PointBatchNorm) or x.ndim == 2 \
                    else x.transpose(1, 2).reshape(-1, c)
                key = (name, bool(kwargs.get("prior", False)))
                calls.setdefault(key, []).append(torch.stack([rows.mean(0), rows.var(0, unbiased=True)]))
            hooks.append(m.register_forward_pre_hook(hook, with_kwargs=True))
    model.eval()
    for m in model.modules():
        if isinstance(m, torch.nn.BatchNorm1d):
            m.train()
    with torch.no_grad():
        for b in batches:
            model(b)
    for h in hooks:
        h.remove()
    return {k: tuple(torch.stack(v).mean(0)) for k, v in calls.items()}


def test_reship_a_shipped_checkpoint_from_its_history(straight_run, data_root, tmp_path, capsys):
    """ship_model.py --checkpoint re-ships a shipped checkpoint without the run folders: the stages
    from its history, the training data from its record (or, for a file without the record, counted
    from --data with --instances or --frames); bad input is refused with the argument named."""
    run_a, _ = straight_run
    ev, ship = tmp_path / "eval", tmp_path / "ship"
    subprocess.run([sys.executable, str(REPO / "scripts" / "eval.py"), "--checkpoint", str(run_a / "final.pt"),
                    "--data", str(data_root), "--split", "train", "--out", str(ev), "--overlays", "0",
                    "--threads", "1"], check=True, capture_output=True)
    ship_cli = load_script("ship_model", "scripts_ship_model")
    ship_cli.main(["--run", str(run_a), "--data", str(data_root), "--eval", str(ev), "--out", str(ship)])
    shipped = ship / "ssp_pose_d_cpu.pt"
    a = torch.load(shipped, weights_only=True)
    params = dict(SSPPose(load_config(run_a / "config.yaml")).named_parameters())
    assert all(a["model"][k].dtype == torch.float16 for k in params)  # the shipped precision

    out = tmp_path / "reship"
    ship_cli.main(["--checkpoint", str(shipped), "--data", str(data_root), "--eval", str(ev), "--out", str(out)])
    card = (out / "MODEL_CARD.md").read_text()
    assert "- steps: 8 in all, 64 samples" in card, card
    b = torch.load(out / "ssp_pose_d_cpu.pt", weights_only=True)
    assert b["history"] == a["history"] and b["training_data"] == a["training_data"]
    # a shipped file from before the training_data record needs --instances
    old = tmp_path / "old.pt"
    torch.save({k: v for k, v in a.items() if k != "training_data"}, old)
    assert ship_cli.main(["--checkpoint", str(old), "--data", str(data_root), "--eval", str(ev), "--out", str(out)]) == 2
    assert "--instances" in capsys.readouterr().err
    assert ship_cli.main(["--checkpoint", str(old), "--data", str(data_root), "--eval", str(ev), "--out", str(out),
                          "--instances", "0"]) == 2
    assert "--instances must be at least 1" in capsys.readouterr().err
    assert ship_cli.main(["--checkpoint", str(old), "--data", str(data_root), "--eval", str(ev), "--out", str(out),
                          "--frames", "7"]) == 2
    assert "fewer than --frames 7" in capsys.readouterr().err
    ship_cli.main(["--checkpoint", str(old), "--data", str(data_root), "--eval", str(ev), "--out", str(out),
                   "--frames", "4"])
    assert torch.load(out / "ssp_pose_d_cpu.pt", weights_only=True)["training_data"]["frames"] == 4
    ship_cli.main(["--checkpoint", str(old), "--data", str(data_root), "--eval", str(ev), "--out", str(out),
                   "--instances", "3"])
    assert torch.load(out / "ssp_pose_d_cpu.pt", weights_only=True)["training_data"]["observations"] >= 3


@pytest.fixture(scope="module")
def val_root(tmp_path_factory) -> Path:
    """A 2-frame validation split (its own root, unseen seed) for the scores during training."""
    return generate_frames(tmp_path_factory.mktemp("val_frames"), "val", scenes=1, frames=2, seed=7)


def test_validation_and_weight_average_in_the_run_folder(data_root, val_root, tmp_path, capsys):
    """--val-data scores the model (and with --ema the average) every --val-every steps into
    log.csv and curves.png; --ema writes final_ema.pt, the average of the steps' weights and
    batch-norm statistics (first copy, then lerp by 1 - decay), and resumes bit-identically."""
    args = ["--config", TINY, "--data", data_root, "--no-progress", "--log-every", 1,
            *sets("train.steps_per_epoch=2", "train.epochs=2")]
    val = ["--val-data", val_root, "--val-frames", 2, "--val-every", 2]
    run = tmp_path / "ema"
    assert cli(*args, *val, "--ema", 0.75, "--out", run, "--max-steps", 2) == 0
    log = read_log(run)
    assert [r["step"] for r in log] == [1, 2]
    for m in ("IoU50", "IoU75", "5deg2cm", "5deg5cm", "10deg5cm"):
        assert math.isnan(log[0][f"val_{m}"]) and math.isnan(log[0][f"ema_val_{m}"])  # step 1: not due
        assert 0 <= log[1][f"val_{m}"] <= 100 and 0 <= log[1][f"ema_val_{m}"] <= 100
    assert (run / "curves.png").stat().st_size > 0
    assert json.loads((run / "run.json").read_text())["ema"] == 0.75

    one = tmp_path / "one"  # the same stream without the average: its first step's weights
    assert cli(*args, "--out", one, "--max-steps", 1) == 0
    w1 = torch.load(one / "final.pt", weights_only=True)["model"]
    w2 = torch.load(run / "final.pt", weights_only=True)["model"]
    ema = torch.load(run / "final_ema.pt", weights_only=True)
    assert ema["step"] == 2 and ema["ema"] == 0.75 and ema["model"].keys() == w2.keys()
    moved = 0
    for k, v in ema["model"].items():
        if v.is_floating_point():
            torch.testing.assert_close(v, w1[k] + 0.25 * (w2[k] - w1[k]), rtol=1e-5, atol=1e-6, msg=k)
            moved += int(not torch.equal(w1[k], w2[k]))
    assert moved > 10  # weights and running statistics both changed between the two steps
    assert any("running_mean" in k and not torch.equal(w1[k], w2[k]) for k in w2)

    resumed = tmp_path / "resumed"
    assert cli(*args, "--ema", 0.75, "--out", resumed, "--max-steps", 1) == 0
    assert cli(*args, "--ema", 0.75, "--out", resumed, "--max-steps", 2, "--resume") == 0
    again = torch.load(resumed / "final_ema.pt", weights_only=True)["model"]
    assert all(torch.equal(again[k], ema["model"][k]) for k in again)
    capsys.readouterr()
    assert cli(*args, "--ema", 0.5, "--out", resumed, "--max-steps", 3, "--resume") == 2
    assert "ema" in capsys.readouterr().err
    for bad in ("1", "-0.1", "1.5"):
        assert cli(*args, "--ema", bad, "--out", tmp_path / f"bad{bad}") == 2
        assert "--ema" in capsys.readouterr().err

    ev, ship = tmp_path / "eval", tmp_path / "ship"  # the average shipped: the card says so
    subprocess.run([sys.executable, str(REPO / "scripts" / "eval.py"), "--checkpoint", str(run / "final_ema.pt"),
                    "--data", str(val_root), "--split", "val", "--out", str(ev), "--overlays", "0",
                    "--threads", "1"], check=True, capture_output=True)
    subprocess.run([sys.executable, str(REPO / "scripts" / "ship_model.py"), "--run", str(run), "--checkpoint",
                    str(run / "final_ema.pt"), "--data", str(data_root), "--eval", str(ev), "--out", str(ship)],
                   check=True, capture_output=True)
    assert "exponential moving average (decay 0.75)" in (ship / "MODEL_CARD.md").read_text()
