"""The background model (picawarp.nerf.background): contraction, disparity samples and
compositing against independent float64 references, gradients (gradcheck), checkpoints, and a
short training on a tiny room scene where it beats the box alone."""

import json
import math

import numpy as np
import pytest
import torch

from picawarp.nerf import background as bg
from picawarp.nerf.render import StratifiedSampler, render_rays
from picawarp.warp_ops import ops

BOX = [[-1.0, -0.5, -0.8], [1.2, 0.7, 0.6]]


class AnalyticField(torch.nn.Module):
    """sigma = softplus(a . x + b0), rgb = sigmoid(W x + V d): smooth, float64, its parameters
    the test's to perturb."""

    def __init__(self, gen, dtype=torch.float64):
        super().__init__()
        kw = dict(generator=gen, dtype=dtype)
        self.a = torch.nn.Parameter(torch.randn(3, **kw))
        self.b0 = torch.nn.Parameter(torch.randn((), **kw))
        self.W = torch.nn.Parameter(torch.randn(3, 3, **kw))
        self.V = torch.nn.Parameter(torch.randn(3, 3, **kw))

    def forward(self, x, d):
        sigma = torch.nn.functional.softplus(x @ self.a + self.b0)
        return sigma, torch.sigmoid(x @ self.W.T + d @ self.V.T)


def random_rays(gen, n, dtype=torch.float64, box=BOX):
    """Rays from cameras outside ``box`` towards points near it (some miss it), clipped to it."""
    centre = torch.tensor(box, dtype=dtype).mean(0)
    away = torch.randn(n, 3, generator=gen, dtype=dtype)
    eye = centre + 4.0 * torch.nn.functional.normalize(away, dim=-1)
    target = centre + 0.8 * torch.randn(n, 3, generator=gen, dtype=dtype)
    d = torch.nn.functional.normalize(target - eye, dim=-1)
    near, far = torch.zeros(n, dtype=dtype), torch.zeros(n, dtype=dtype)
    lo, hi = (torch.tensor(v, dtype=dtype) for v in box)
    t0, t1 = (lo - eye) / d, (hi - eye) / d
    tn = torch.minimum(t0, t1).max(-1).values.clamp(min=0)
    tf = torch.maximum(t0, t1).min(-1).values
    hit = tf > tn
    near[hit], far[hit] = tn[hit], tf[hit]
    return ops.Rays(eye, d, near, far, hit)


def contract_reference(x, centre, half):
    """Point by point, from the formula."""
    out = []
    for p in x.reshape(-1, 3):
        y = (p - centre) / half
        r = max(abs(float(v)) for v in y)
        out.append(y if r <= 1 else (2 - 1 / r) * y / r)
    return torch.stack(out).reshape(x.shape)


def background_reference(field, rays, box, k, view_dependent=False):
    """C_bg of each ray by a loop: samples at bin centres in u = 1 - t0 / t, the last opaque;
    the field seen along the ray's direction, or (diffuse) along the zero vector."""
    lo, hi = (torch.tensor(v, dtype=torch.float64) for v in box)
    centre, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
    colours = []
    for r in range(len(rays)):
        o, d = rays.origins[r], rays.dirs[r]
        if bool(rays.hit[r]):
            t0 = float(rays.far[r])
        else:  # the distance of the camera to the box
            gap = [max(float(lo[i] - o[i]), 0.0, float(o[i] - hi[i])) for i in range(3)]
            t0 = math.sqrt(sum(g * g for g in gap))
        c, T = torch.zeros(3, dtype=torch.float64), 1.0
        for j in range(k):
            t = t0 / (1 - (j + 0.5) / k)
            x = contract_reference((o + t * d)[None], centre, half)
            sigma, rgb = field(x, d[None] if view_dependent else 0 * d[None])
            if j == k - 1:
                alpha = 1.0
            else:
                length = t0 / (1 - (j + 1) / k) - t0 / (1 - j / k)
                alpha = 1 - math.exp(-float(sigma[0]) * length)
            c = c + T * alpha * rgb[0]
            T *= 1 - alpha
        colours.append(c)
    return torch.stack(colours)


def test_contraction_keeps_the_box_and_puts_its_outside_in_the_shell(rng):
    lo, hi = (torch.tensor(v, dtype=torch.float64) for v in BOX)
    centre, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
    x = centre + half * 6 * (torch.rand(500, 3, generator=rng, dtype=torch.float64) - 0.5)
    c = bg.contract(x, centre, half)
    torch.testing.assert_close(c, contract_reference(x, centre, half))
    inside = ((x >= lo) & (x <= hi)).all(-1)
    torch.testing.assert_close(c[inside], ((x - centre) / half)[inside])
    r = c[~inside].abs().amax(-1)
    assert bool((r > 1).all() and (r < 2).all())
    far = bg.contract(centre + torch.tensor([[1e9, 2e8, -3e8]], dtype=torch.float64), centre, half)
    assert float(far.abs().max()) == pytest.approx(2.0, abs=1e-6)


def test_disparity_bins_stratify_beyond_the_start(rng):
    t0 = 1 + torch.rand(7, generator=rng, dtype=torch.float64)
    t, delta = bg.disparity_bins(t0, 8, seed=3, jitter=True)
    u = 1 - t0[:, None] / t
    k = torch.arange(8, dtype=torch.float64)
    assert bool(((u >= k / 8) & (u < (k + 1) / 8)).all())  # one sample in each bin of u
    assert bool((t[:, 1:] > t[:, :-1]).all() and (t[:, 0] >= t0).all())
    edges = t0[:, None] / (1 - torch.arange(9, dtype=torch.float64) / 8)[:-1]
    torch.testing.assert_close(delta[:, :-1], edges[:, 1:] - edges[:, :-1])
    assert bool(torch.isinf(delta[:, -1]).all())
    again, _ = bg.disparity_bins(t0, 8, seed=3, jitter=True)
    assert torch.equal(t, again)  # the seed decides the jitter


def test_composite_background_matches_a_loop(rng):
    R, K = 9, 6
    sigma = 3 * torch.rand(R, K, generator=rng, dtype=torch.float64)
    rgb = torch.rand(R, K, 3, generator=rng, dtype=torch.float64)
    delta = torch.rand(R, K, generator=rng, dtype=torch.float64)
    out = bg.composite_background(sigma, rgb, delta)
    for r in range(R):
        c, T = torch.zeros(3, dtype=torch.float64), 1.0
        for k in range(K):
            alpha = 1.0 if k == K - 1 else 1 - math.exp(-float(sigma[r, k] * delta[r, k]))
            c, T = c + T * alpha * rgb[r, k], T * (1 - alpha)
        torch.testing.assert_close(out[r], c)


@pytest.mark.parametrize("view_dependent", [False, True])
def test_background_model_matches_the_reference(rng, view_dependent):
    field = AnalyticField(rng)
    cfg = bg.BackgroundConfig(box=BOX, samples=7, view_dependent=view_dependent)
    model = bg.BackgroundModel(cfg, field=field)
    rays = random_rays(rng, 40)
    assert 3 < int(rays.hit.sum()) < 37  # rays that meet the box and rays that miss it
    with torch.no_grad():
        out = model(rays, jitter=False)
        ref = background_reference(field, rays, BOX, 7, view_dependent)
    torch.testing.assert_close(out, ref)


def test_directional_background_is_a_colour_of_the_direction(rng):
    field = AnalyticField(rng)
    model = bg.BackgroundModel(bg.BackgroundConfig(box=BOX, kind="directional"), field=field)
    rays = random_rays(rng, 10)
    moved = ops.Rays(rays.origins + 5.0, rays.dirs, rays.near, rays.far, rays.hit)
    with torch.no_grad():
        torch.testing.assert_close(model(rays), field(rays.dirs, rays.dirs)[1])
        torch.testing.assert_close(model(moved), model(rays))  # no parallax


def test_composite_with_background_gradcheck(rng):
    """C = C_box + (1 - A_box) C_bg through the Warp compositing (its backward) and the
    background model, against finite differences, in float64."""
    rays = random_rays(rng, 6)
    box_field, bg_field = AnalyticField(rng), AnalyticField(rng)
    model = bg.BackgroundModel(bg.BackgroundConfig(box=BOX, samples=5, view_dependent=True),
                               field=bg_field)
    names = [n for n, _ in box_field.named_parameters()]
    values = [p.detach().clone() for p in [*box_field.parameters(), *bg_field.parameters()]]

    def render(*params):
        box_params = dict(zip(names, params[:4]))
        bg_params = {f"field.{n}": v for n, v in zip(names, params[4:])}
        def field_fn(x, d):
            return torch.func.functional_call(box_field, box_params, (x, d))

        def background(rays, **kw):
            return torch.func.functional_call(model, bg_params, (rays,), kw)

        out = render_rays(field_fn, rays, StratifiedSampler(6), background, jitter=False)
        return out.color, out.opacity

    inputs = [v.requires_grad_(True) for v in values]
    assert torch.autograd.gradcheck(render, inputs, eps=1e-6, atol=1e-6)


def test_hash_background_gradcheck(rng):
    """The default model (hash encoding + MLPs) in float64: the gradient of C_bg with respect
    to its table and weights."""
    cfg = bg.BackgroundConfig(box=BOX, samples=4, levels=2, log2_table=6, min_res=2, max_res=4,
                              hidden=4)
    model = bg.BackgroundModel(cfg).double()
    with torch.no_grad():  # a table away from 0, so that every term contributes
        model.field.table.uniform_(-1, 1, generator=rng)
    rays = random_rays(rng, 5)
    names = [n for n, _ in model.named_parameters()]
    inputs = [p.detach().clone().requires_grad_(True) for p in model.parameters()]

    def colour(*params):
        values = dict(zip(names, params))
        return torch.func.functional_call(model, values, (rays,), {"jitter": False})

    assert torch.autograd.gradcheck(colour, inputs, eps=1e-6, atol=1e-6)


# ---- the run: defaults, checkpoints, training ------------------------------------------------

CPU = torch.device("cpu")


def test_auto_is_on_for_images_without_alpha_and_off_with_it():
    from picawarp.train.config import TrainConfig, advanced_help
    from picawarp.train.defaults import resolve

    assert resolve(TrainConfig(), CPU, 64, alpha=False).background_model == "on"
    assert resolve(TrainConfig(), CPU, 64, alpha=True).background_model == "off"
    assert resolve(TrainConfig(), CPU, 64).background_model == "off"  # (alpha unless told)
    for given in ("on", "off"):
        cfg = resolve(TrainConfig(background_model=given), CPU, 64, alpha=given == "on")
        assert cfg.background_model == given and resolve(cfg, CPU, 64) == cfg
    assert "background_model (default: 'auto')" in advanced_help()
    # a checkpoint from before the background model has none
    assert TrainConfig.from_dict({}).background_model == "off"


# The tiny room's training: an MLP field small enough for a few seconds a run, a coarse grid.
TINY = {"field": "mlp", "width": 96, "depth": 6, "pos_freqs": 6, "dir_freqs": 2, "lr": 5e-3,
        "lr_final": 2e-3, "rays": 256, "batch_samples": 2048, "warmup": 30, "occ_res": 24,
        "val_every": 0, "background_samples": 16, "hash_log2_table": 12, "stage2": "off",
        "turntable_frames": 0}


@pytest.fixture(scope="module")
def tiny_room(tmp_path_factory):
    from picawarp.data import room

    root = tmp_path_factory.mktemp("room") / "data"
    room.room_dataset(root, res=24, n_train=40, n_val=2, n_test=4, supersample=1)
    return root


def tiny_trainer(root, **settings):
    from picawarp.train.config import TrainConfig
    from picawarp.train.run import load_views
    from picawarp.train.trainer import Trainer

    cfg = TrainConfig(data=str(root), **{**TINY, **settings})
    views, split = load_views(root, "train", cfg, CPU)
    return Trainer(cfg, views, tuple(map(tuple, split.box.tolist())), CPU), views


def test_images_without_alpha_train_a_background_model(tiny_room):
    trainer, views = tiny_trainer(tiny_room)
    assert trainer.cfg.background_model == "on" and trainer.background_model is not None
    assert trainer.miss_pixels.numel() > 0 and trainer.miss_ratio > 0
    before = [p.detach().clone() for p in trainer.background_model.parameters()]
    for _ in range(3):
        trainer.train_step()
    after = list(trainer.background_model.parameters())
    assert any(not torch.equal(a, b) for a, b in zip(before, after))  # its optimizer steps it
    trainer.begin_stage2()  # stage 2 leaves the background as stage 1 trained it
    frozen = [p.detach().clone() for p in trainer.background_model.parameters()]
    trainer.train_step()
    assert all(torch.equal(a, b) for a, b in zip(frozen, trainer.background_model.parameters()))


def test_checkpoint_round_trip_keeps_the_background(tiny_room, tmp_path):
    from picawarp.train.checkpoint import load_checkpoint, load_field

    trainer, views = tiny_trainer(tiny_room)
    for _ in range(4):
        trainer.train_step()
    trainer.save(tmp_path / "checkpoint.pt")
    state = load_checkpoint(tmp_path / "checkpoint.pt")  # torch.load(weights_only=True)
    trained = load_field(tmp_path / "checkpoint.pt")
    assert trained.background is not None and trained.render_background is trained.background
    for (name, a), b in zip(trainer.background_model.state_dict().items(),
                            trained.background.state_dict().values()):
        assert torch.equal(a, b), name
    # the loaded run renders what the trainer renders: the background included
    ours = trainer.render(views, 0).color
    theirs = trained.render(views.c2w[0], views.intrinsics[0], views.height, views.width).color
    torch.testing.assert_close(theirs, ours)
    # resumed, the next step is the uninterrupted one's (weights, Adam's moments)
    again, _ = tiny_trainer(tiny_room)
    again.load(state)
    trainer.train_step()
    again.train_step()
    for a, b in zip(trainer.background_model.parameters(), again.background_model.parameters()):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    # a run without one refuses a checkpoint with one (and the other way round)
    off, _ = tiny_trainer(tiny_room, background_model="off")
    from picawarp.checks import UserError
    with pytest.raises(UserError, match="background model"):
        off.load(state)


@pytest.mark.slow
def test_the_background_model_trains_the_room_far_better_than_the_box_alone(tiny_room, tmp_path):
    """The same 300 steps, with and without: the box alone renders --background where its rays
    miss it and fog where they meet it. The room is low in contrast (the training images' mean
    colour, everywhere, scores 18.7 dB on the test views): the model has to beat that clearly."""
    import picawarp
    from picawarp.data import captures
    from picawarp.geometry.metrics import psnr_from_mse

    train, test = (captures.load_split(tiny_room, s) for s in ("train", "test"))
    mean = train.images.reshape(-1, 3).mean(0)
    constant = psnr_from_mse(float(((test.images - mean) ** 2).mean()))
    psnr = {}
    for mode in ("on", "off"):
        r = picawarp.train({"data": str(tiny_room), "iters": 300, "background_model": mode, **TINY},
                           out=tmp_path / mode)
        psnr[mode] = r.metrics["test_psnr"]
        assert r.metrics["config"]["background_model"] == mode
    print(psnr, constant)  # measured: on 22.2, off 7.1, the constant 18.7
    assert psnr["on"] > constant + 2.0 and psnr["on"] > psnr["off"] + 10.0, (psnr, constant)


@pytest.mark.cuda
def test_background_on_cuda_matches_the_cpu_and_trains_there(tiny_room, rng):
    """The same model on CUDA (device from its weights and the rays'), and a training step,
    a checkpoint and a render there: nothing falls back to the CPU."""
    cuda = torch.device("cuda")
    model = bg.BackgroundModel(bg.BackgroundConfig(box=BOX, samples=8, log2_table=12))
    rays = random_rays(rng, 64, dtype=torch.float32)
    with torch.no_grad():
        cpu = model(rays, jitter=False)
        gpu = model.to(cuda)(ops.Rays(*(getattr(rays, k).to(cuda) for k in
                                        ("origins", "dirs", "near", "far", "hit"))), jitter=False)
    torch.testing.assert_close(gpu.cpu(), cpu, atol=1e-4, rtol=1e-4)
    from picawarp.train.config import TrainConfig
    from picawarp.train.run import load_views
    from picawarp.train.trainer import Trainer

    cfg = TrainConfig(data=str(tiny_room), **{**TINY, "device": "cuda"})
    views, split = load_views(tiny_room, "train", cfg, cuda)
    trainer = Trainer(cfg, views, tuple(map(tuple, split.box.tolist())), cuda)
    assert trainer.background_model is not None
    for _ in range(3):
        assert torch.isfinite(trainer.train_step())
    assert all(p.device.type == "cuda" for p in trainer.background_model.parameters())
    out = trainer.render(views, 0)
    assert out.color.device.type == "cuda" and bool(torch.isfinite(out.color).all())
