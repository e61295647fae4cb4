"""The trainer: every model trains, exact resume, checkpoints, interruption, hard cases."""

from __future__ import annotations

import math
import os
import signal

import numpy as np
import pytest
import torch

from lunar_satnerf import load_field, train_field
from lunar_satnerf.errors import ConfigError, SatNerfError
from tests.lunar_satnerf.synthetic import make_dataset

MODELS = ("nerf", "rff", "gaussnerf", "snerf", "satnerf")


def _finite_run(field):
    assert field.skipped_steps == 0
    for rec in field.history:
        assert math.isfinite(rec["loss"]) and rec["psnr"] > 0, rec
    for name, p in field.model.named_parameters():
        assert torch.isfinite(p).all(), name


@pytest.mark.parametrize("model", MODELS)
def test_every_model_trains_and_its_loss_falls(model, tiny_dataset, tiny):
    over = dict(tiny, batch_rays=128, lr=1e-2, lr_final=3e-3)
    field = train_field(tiny_dataset, model, iters=150, progress=False, **over)
    assert field.step == 150 and [h["iter"] for h in field.history][-1] == 150
    assert set(field.history[0]) >= {"iter", "seconds", "loss", "psnr"}
    _finite_run(field)
    first = field.history[0]["psnr"]
    last = np.mean([h["psnr"] for h in field.history[-3:]])
    assert last > first + 1.0, (model, first, last)


def test_resumed_checkpoint_equals_an_uninterrupted_run(tiny_dataset, tiny, tmp_path):
    over = dict(tiny, kind="hash", sampler="occupancy")  # the occupancy grid's refreshes are state too
    ref = train_field(tiny_dataset, "satnerf", iters=20, progress=False, seed=4, **over)
    ckpt = tmp_path / "ckpt.pt"
    stopped = train_field(tiny_dataset, "satnerf", iters=20, progress=False, seed=4, checkpoint=ckpt,
                          callback=lambda rec, f: rec["iter"] >= 10, **over)
    assert stopped.interrupted and stopped.step == 10
    resumed = train_field(tiny_dataset, "satnerf", iters=20, progress=False, resume=ckpt)
    assert resumed.step == 20 and not resumed.interrupted
    for (name, a), b in zip(ref.model.state_dict().items(), resumed.model.state_dict().values()):
        assert torch.equal(a, b), name
    assert torch.equal(ref.occupancy.density, resumed.occupancy.density)
    assert [h["loss"] for h in ref.history] == [h["loss"] for h in resumed.history]


def test_save_load_round_trip_weights_only(tiny_dataset, tiny, tmp_path):
    field = train_field(tiny_dataset, "snerf", iters=10, progress=False, **tiny)
    path = field.save(tmp_path / "field.pt")
    raw = torch.load(path, weights_only=True)  # plain containers and tensors only
    assert raw["format"] == "lunar-satnerf/field" and raw["step"] == 10
    back = load_field(path)
    assert back.config == field.config and back.history == field.history
    cam = back.dataset.load_camera(0)
    a = field.render_view(cam, step=4.0)
    b = back.render_view(cam, step=4.0)
    np.testing.assert_array_equal(a["radiance"], b["radiance"])
    with pytest.raises(SatNerfError, match="not a lunar-satnerf field"):
        torch.save({"x": 1}, tmp_path / "other.pt")
        load_field(tmp_path / "other.pt")
    with pytest.raises(SatNerfError, match="does not exist"):
        load_field(tmp_path / "missing.pt")


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_ctrl_c_stops_cleanly_and_keeps_the_checkpoint(tiny_dataset, tiny, tmp_path, signum):
    """Ctrl-C (SIGINT), and SIGTERM alike: the step ends, the checkpoint is written, the handler
    that was there before comes back."""
    ckpt = tmp_path / "ckpt.pt"
    sent = []

    def interrupt(rec, field):
        if rec["iter"] >= 10 and not sent:
            sent.append(rec["iter"])
            os.kill(os.getpid(), signum)

    # a shell that starts the tests in the background leaves SIGINT ignored; start from Python's own
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    before = signal.getsignal(signal.SIGTERM)
    try:
        field = train_field(tiny_dataset, "nerf", iters=200, progress=False, checkpoint=ckpt, callback=interrupt,
                            **tiny)
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # the handlers were restored
        assert signal.getsignal(signal.SIGTERM) is before
    finally:
        signal.signal(signal.SIGINT, previous)
    assert field.interrupted and field.stop_signal == signum and 10 <= field.step < 200
    assert load_field(ckpt).step == field.step


def test_budgets_progress_bar_and_errors(tiny_dataset, tiny):
    field = train_field(tiny_dataset, "nerf", max_seconds=1.0, progress=True, **tiny)
    assert 0 < field.seconds < 3.0 and field.step > 0
    with pytest.raises(ConfigError, match="'anchors' must be one of"):
        train_field(tiny_dataset, "snerf", iters=2, anchors=("sonar",), progress=False, **tiny)
    with pytest.raises(ConfigError, match="unknown option"):
        train_field(tiny_dataset, "snerf", iters=2, progress=False, colour=1)
    with pytest.raises(ConfigError, match="iters"):
        train_field(tiny_dataset, "snerf", iters=0, progress=False)
    with pytest.raises(ConfigError, match="unknown model"):
        train_field(tiny_dataset, "surfacee", iters=2, progress=False)
    with pytest.raises(ConfigError, match="unknown clock 'sundial'; use one of wall, cpu"):
        train_field(tiny_dataset, "nerf", iters=2, progress=False, clock="sundial")


def test_a_cpu_time_budget_counts_the_processes_cpu_seconds(tiny_dataset, tiny, monkeypatch):
    """``clock="cpu"``: a budget on a shared machine that does not shrink when others run; here the
    process clock is made to advance 0.125 s per reading (one step: two readings, 0.125 s apart),
    so a 1-s budget is exactly 8 steps, however long they take on the wall clock."""
    from lunar_satnerf import train as train_module

    ticks = iter(range(10**6))
    monkeypatch.setattr(train_module, "CLOCKS", {**train_module.CLOCKS, "cpu": lambda: 0.125 * next(ticks)})
    field = train_field(tiny_dataset, "nerf", max_seconds=1.0, progress=False, clock="cpu", **tiny)
    assert field.step == 8 and field.seconds == pytest.approx(1.0)


def test_same_seed_same_parameters(tiny_dataset, tiny):
    a = train_field(tiny_dataset, "rff", iters=8, seed=7, progress=False, **tiny)
    b = train_field(tiny_dataset, "rff", iters=8, seed=7, progress=False, **tiny)
    c = train_field(tiny_dataset, "rff", iters=8, seed=8, progress=False, **tiny)
    pa, pb, pc = (torch.cat([p.flatten() for p in f.model.parameters()]) for f in (a, b, c))
    assert torch.equal(pa, pb) and not torch.equal(pa, pc)


# ---- hard cases: 200 steps each, losses / gradients / parameters finite ------------------------

HARD = {
    "all_black": dict(black=(0, 1, 2)),
    "sun_elevation_0.5deg": dict(sun_elevation=0.5),
    "single_view": dict(views=1),
    "grazing_views": dict(off_nadir=80.0),
}


@pytest.mark.parametrize("case", sorted(HARD))
def test_hard_cases_stay_finite_for_200_steps(case, tmp_path, tiny):
    """satnerf with lunar-Lambert shading: normals, the geometric sun visibility (shadow rays up
    to grazing Suns), ambient and beta are exercised; the learned visibility head and its solar
    correction by tests/lunar_satnerf/test_depth.py, the learned-shading path by the test above."""
    root = make_dataset(tmp_path / case, size=16, **{"views": 3, **HARD[case]})
    over = dict(tiny, solar_fraction=0.5, batch_rays=32)
    field = train_field(root, "satnerf", iters=200, progress=False, shading="lunar-lambert", **over)
    _finite_run(field)
    assert len(field.history) == 51 and field.model.visibility_mode == "geometric"  # step 1, then every 4
    dem = field.extract_dem(min_opacity=0.0)
    assert np.isfinite(dem.heights).all()


def test_coarse_to_fine_and_distortion_loss_in_training(tiny_dataset, tiny):
    seen = []
    field = train_field(tiny_dataset, "snerf", iters=20, progress=False, coarse_to_fine=0.5, distortion_weight=0.01,
                        callback=lambda rec, f: seen.append(float(f.model.encoding.alpha)), **tiny)
    assert seen[0] < 0.5 and seen[-1] == 1.0 and seen == sorted(seen)
    assert "distortion" in field.history[-1] and field.history[-1]["distortion"] > 0
    _finite_run(field)


# ---- history, random state, checkpoints, signals (issue 16) ------------------------------------


@pytest.mark.parametrize("budget", [dict(iters=21), dict(iters=1000), dict(max_seconds=1.5)])
def test_history_holds_at_least_20_records_over_any_budget(tiny_dataset, tiny, budget):
    over = dict(tiny, batch_rays=32)
    if budget.get("iters") == 1000:
        over["n_coarse"] = over["n_fine"] = 4
    field = train_field(tiny_dataset, "nerf", progress=False, **budget, **over)
    assert len(field.history) >= min(20, field.step), (len(field.history), field.step)
    assert field.history[-1]["iter"] == field.step
    for rec in field.history:
        assert set(rec) >= {"iter", "seconds", "loss", "psnr", "lr"}
    if "iters" in budget:  # a step budget: records every iters // 50 steps, after the first
        every = max(1, budget["iters"] // 50)
        assert [h["iter"] for h in field.history] == sorted({1, *range(every, field.step + 1, every)})


def test_training_leaves_the_callers_random_state_alone(tiny_dataset, tiny):
    torch.manual_seed(1234)
    expected = torch.rand(4)
    torch.manual_seed(1234)
    a = train_field(tiny_dataset, "rff", iters=3, seed=9, progress=False, **tiny)
    assert torch.equal(torch.rand(4), expected)  # the global generator is where the caller left it
    torch.manual_seed(99)
    b = train_field(tiny_dataset, "rff", iters=3, seed=9, progress=False, **tiny)
    for x, y in zip(a.model.parameters(), b.model.parameters()):  # and the seed alone decides the result
        assert torch.equal(x, y)


def test_checkpoints_every_interval_and_a_failed_write_keeps_the_previous(tiny_dataset, tiny, tmp_path,
                                                                         monkeypatch):
    import time

    from lunar_satnerf.errors import OutputError

    ckpt = tmp_path / "ckpt.pt"
    seen = set()

    def watch(rec, field):  # the checkpoint on disk while training goes on
        time.sleep(0.05)
        if ckpt.is_file():
            seen.add(torch.load(ckpt, weights_only=True)["step"])

    over = dict(tiny, checkpoint_every=10 ** 6)  # no step-based checkpoint: only the clock's and the last
    field = train_field(tiny_dataset, "nerf", max_seconds=1.0, progress=False, checkpoint=ckpt,
                        checkpoint_seconds=0.2, callback=watch, **over)
    assert len(seen) >= 3 and max(seen) < field.step  # several, while training, none of them the last
    good = ckpt.read_bytes()

    def torn(obj, f):
        f.write(b"PK\x03\x04 half a checkpoint")
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(torch, "save", torn)
    with pytest.raises(OutputError, match="the disk is full"):
        field.save(ckpt)
    assert ckpt.read_bytes() == good and sorted(p.name for p in tmp_path.iterdir()) == ["ckpt.pt"]


def test_a_second_ctrl_c_interrupts_at_once(tiny_dataset, tiny, tmp_path):
    def twice(rec, field):
        if rec["iter"] >= 4:
            os.kill(os.getpid(), signal.SIGINT)  # the first asks to stop after the step ...
            os.kill(os.getpid(), signal.SIGINT)  # ... the second does not wait

    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        with pytest.raises(KeyboardInterrupt):
            train_field(tiny_dataset, "nerf", iters=200, progress=False, callback=twice, **tiny)
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    finally:
        signal.signal(signal.SIGINT, previous)


def test_a_step_horizon_decays_the_learning_rate_whatever_the_budget():
    from lunar_satnerf.config import make_config
    from lunar_satnerf.train import learning_rate

    cfg = make_config("rff", lr=1e-2, lr_final=1e-3, lr_warmup=0, lr_decay_steps=100)
    # hand-worked: lr (lr_final / lr) ** min(step / 100, 2), the budget's progress ignored
    for step, progress, expect in ((0, 0.9, 1e-2), (50, 0.0, 1e-2 * 0.1 ** 0.5), (100, 0.01, 1e-3),
                                   (150, 1.0, 1e-2 * 0.1 ** 1.5), (200, 0.3, 1e-4), (10_000, 1.0, 1e-4)):
        assert learning_rate(cfg, step, progress) == pytest.approx(expect, rel=1e-12)
    # 0 (the default) keeps the decay over the budget
    over_budget = make_config("rff", lr=1e-2, lr_final=1e-3, lr_warmup=0)
    assert over_budget.train.lr_decay_steps == 0
    assert learning_rate(over_budget, 10_000, 0.5) == pytest.approx(1e-2 * 0.1 ** 0.5, rel=1e-12)
    assert learning_rate(over_budget, 0, 1.0) == pytest.approx(1e-3, rel=1e-12)
    with pytest.raises(ConfigError, match="lr_decay_steps"):
        make_config("rff", lr_decay_steps=-1)


def test_train_field_follows_the_step_horizon(tiny_dataset, tiny):
    field = train_field(tiny_dataset, "rff", iters=40, progress=False, **dict(tiny, lr=1e-2, lr_final=1e-3,
                                                                             lr_warmup=0, lr_decay_steps=10))
    # past twice the horizon the rate is lr_final^2 / lr, not the budget's lr_final
    assert field.history[-1]["lr"] == pytest.approx(1e-4, rel=1e-6)
