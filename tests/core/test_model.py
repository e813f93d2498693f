"""The torch networks: what each system contains, shapes, configs that round-trip, exported kernels."""

import copy

import numpy as np
import pytest
import torch

from ddcccae_core.common.errors import ModelFileError
from ddcccae_core.research.model import MLP, AutoencoderConfig, GestureModel, ModelConfig, PostFilterConfig, mlp_arrays, predict_sequence
from tests.rounding import U32, gamma

SMALL = dict(speech_ae=AutoencoderConfig(hidden=(48, 24), embed=8), motion_ae=AutoencoderConfig(hidden=(40,), embed=6),
             postfilter=PostFilterConfig(hidden=(32,), embed=8, window=12, hop=4))


@pytest.mark.parametrize("system, kind, nets", [
    ("d-dcccae", "wave", {"speech_encoder", "speech_decoder", "motion_encoder", "motion_decoder", "regression",
                          "postfilter_encoder", "postfilter_decoder"}),
    ("dcccae", "wave", {"speech_encoder", "speech_decoder", "regression", "postfilter_encoder", "postfilter_decoder"}),
    ("mfcc", "mfcc", {"regression", "postfilter_encoder", "postfilter_decoder"}),
])
def test_each_system_has_its_networks_and_maps_windows_to_motion_windows(system, kind, nets):
    torch.manual_seed(0)
    model = GestureModel(ModelConfig(system=system, speech_kind=kind, **SMALL))
    assert set(model.networks()) == nets
    dx = 500 if kind == "wave" else 39
    x = torch.randn(5, 7 * dx)
    assert model.predict_windows(x).shape == (5, 7 * 135)
    assert model.filter_windows(torch.randn(3, 12 * 135)).shape == (3, 12 * 135)
    if system != "mfcc":
        h, rec = model.speech_ae(x)
        assert h.shape == (5, 8) and rec.shape == x.shape
    if system == "d-dcccae":
        assert model.regression.sizes == [8, 256, 256, 6]  # speech embedding -> motion embedding
        assert model.motion_ae.decoder.sizes == [6, 40, 7 * 135]


def test_predict_sequence_gives_one_frame_per_speech_frame():
    torch.manual_seed(1)
    model = GestureModel(ModelConfig(**SMALL))
    for t in (1, 5, 13, 40):  # shorter and longer than a window and a post-filter stretch
        out = predict_sequence(model, np.random.default_rng(t).standard_normal((t, 500)).astype(np.float32))
        assert out.shape == (t, 135) and out.dtype == np.float32 and np.isfinite(out).all()


def test_config_round_trips_through_plain_dicts():
    cfg = ModelConfig(system="dcccae", context=2, **SMALL)
    d = cfg.to_dict()
    assert d["speech_ae"]["hidden"] == [48, 24]  # JSON/TOML lists, not tuples
    assert ModelConfig.from_dict(d) == cfg
    assert GestureModel(ModelConfig.from_dict(d)).config.width == 5


@pytest.mark.parametrize("change, message", [
    ({"system": "lstm"}, "unknown system 'lstm'"),
    ({"system": "mfcc", "speech_kind": "wave"}, "needs speech_kind = 'mfcc'"),
    ({"speech_kind": "spectrogram"}, "unknown speech_kind"),
    ({"speech_ae": {"hidden": [0]}}, r"\[model.speech_ae\] hidden must be a list of layer widths, integers from 1"),
    ({"speech_ae": {"activation": "gelu"}}, "activation 'gelu'"),
    ({"postfilter": {"hop": 40}}, "1 <= hop <= window"),
    ({"speech_ae": {"layers": 3}}, r"unknown setting\(s\) in \[model.speech_ae\]: layers"),
    ({"depth": 3}, "unknown model setting 'depth'"),
])
def test_bad_configs_raise_model_file_error(change, message):
    with pytest.raises(ModelFileError, match=message):
        ModelConfig.from_dict(change)


def test_exported_kernels_reproduce_the_torch_layers():
    torch.manual_seed(2)
    model = GestureModel(ModelConfig(**SMALL))
    arrays = mlp_arrays("motion_decoder", model.motion_ae.decoder)
    assert arrays["motion_decoder.0.kernel"].shape == (6, 40) and arrays["motion_decoder.1.bias"].shape == (945,)
    z = torch.randn(4, 6)
    (w0, b0), (w1, b1) = [(arrays[f"motion_decoder.{i}.kernel"], arrays[f"motion_decoder.{i}.bias"]) for i in (0, 1)]
    h = np.tanh(z.numpy() @ w0 + b0)
    out = h @ w1 + b1
    # numpy and torch: two float32 runs, each within this of the exact layers. Per layer
    # gamma(n)·Σ|terms| (tests/rounding.py); tanh adds up to 4 ulps and passes the first
    # layer's error on with slope <= 1, the second layer through |weights|.
    g = gamma(6 + 40 + 8)
    first = g * (np.abs(z.numpy()) @ np.abs(w0) + np.abs(b0)) + 8 * U32 * np.abs(h)
    bound = g * (np.abs(h) @ np.abs(w1) + np.abs(b1)) + first @ np.abs(w1)
    assert (np.abs(out - model.motion_ae.decoder(z).detach().numpy()) <= 2 * bound).all()
    assert 2 * bound.max() < 1e-3 * np.abs(out).max()  # a transposed or misplaced kernel is off by far more


def test_residual_post_filter_starts_as_the_identity():
    torch.manual_seed(3)
    model = GestureModel(ModelConfig(postfilter=PostFilterConfig(hidden=(32,), embed=8, window=12, hop=4,
                                                                 residual=True)))
    x = torch.randn(5, 12 * 135)
    assert torch.equal(model.filter_windows(x), x)
    plain = GestureModel(ModelConfig(postfilter=PostFilterConfig(hidden=(32,), embed=8, window=12, hop=4)))
    assert not torch.allclose(plain.filter_windows(x), x)


def _mse_shadow(mlp, z, target):
    """Σ|terms| of ``mlp.mse(z, target)`` and of each of its gradients (see tests/rounding.py).

    The same expanded loss on absolute values with every minus made a plus, in float64, with
    the hidden layers linear on |weights|: |tanh(a)|, relu(a) <= |a| and their slopes are <= 1,
    so this majorises every term of the float32 forward and backward passes.
    """
    params = [p.detach().double().abs().requires_grad_() for p in mlp.parameters()]
    h = z0 = z.detach().double().abs().requires_grad_()
    pairs = list(zip(params[0::2], params[1::2]))
    for w, b in pairs[:-1]:
        h = h @ w.T + b
    (w, b), x = pairs[-1], target.detach().double().abs()
    n, d = x.shape
    total = (((h @ (w.T @ w) + 2 * (x @ w)) * h).sum() + 2 * (h.sum(dim=0) @ (w.T @ b)) + n * (b @ b)
             + 2 * (b @ x.sum(dim=0)) + (x * x).sum()) / (n * d)
    return total, torch.autograd.grad(total, [z0, *params])


@pytest.mark.parametrize("sizes, activation, fit", [
    ([8, 24, 945], "tanh", False),  # a fresh decoder: error of the order of the target
    ([8, 24, 945], "tanh", True),  # a good fit: the loss is 1e-4 of the target's energy
    ([6, 3500], "relu", False),  # a single linear layer (no hidden layer)
    ([5, 16, 16, 40], "relu", True),
])
def test_mlp_mse_equals_the_direct_loss_and_its_gradients(sizes, activation, fit):
    torch.manual_seed(sizes[-1])
    mlp = MLP(sizes, activation)
    z = torch.randn(300, sizes[0], requires_grad=True)
    with torch.no_grad():
        target = mlp(z) + (0.01 if fit else 1.0) * torch.randn(300, sizes[-1]) + 0.5
    fused = mlp.mse(z, target)
    fused_grads = torch.autograd.grad(fused, [z, *mlp.parameters()])
    assert fused.dtype == torch.float32 and fused.shape == ()
    # Against the direct loss in float64 (its own error is ~1e-16 of the terms): the float32
    # fused form is off by at most gamma(n)·Σ|terms| in any summation order, n the roundings
    # along a term (the batch, each width forward and back, a few element-wise steps).
    mlp64, z64 = copy.deepcopy(mlp).double(), z.detach().double().requires_grad_()
    exact = torch.nn.functional.mse_loss(mlp64(z64), target.double())
    exact_grads = torch.autograd.grad(exact, [z64, *mlp64.parameters()])
    shadow, shadow_grads = _mse_shadow(mlp, z, target)
    g = gamma(len(z) + 2 * sum(sizes) + 4 * len(sizes))
    assert abs(fused.item() - exact.item()) <= g * shadow.item() + U32 * exact.item()  # + the cast to float32
    assert g * shadow.item() < 2e-3 * exact.item()  # the bound is tight enough to catch a wrong term
    for a, b, s in zip(fused_grads, exact_grads, shadow_grads):
        assert a.dtype == torch.float32 and a.shape == b.shape
        assert ((a.double() - b).abs() <= g * s).all()
        assert g * s.max() < 0.05 * b.abs().max()


def test_mlp_mse_matches_float64_better_than_a_float32_dot():
    # The expanded form cancels terms 3.7e4x the loss; its float64 accumulation must hold.
    # A measured bound, not a derived one: for this cancellation gamma(n)·Σ|terms| is 0.13
    # of the loss, while the float32 products' errors average out over the 7 M terms.
    # Measured 6e-6 (MKL default, 1 thread, MKL_CBWR=AVX) and 1.3e-5 (MKL_CBWR=COMPATIBLE).
    torch.manual_seed(7)
    mlp = MLP([16, 64, 3500], "tanh")
    z = torch.randn(2048, 16)
    with torch.no_grad():
        target = mlp(z) + 0.01 * torch.randn(2048, 3500)
        exact = ((mlp.double()(z.double()) - target.double()) ** 2).mean().item()
        mlp.float()
        assert abs(mlp.mse(z, target).item() - exact) <= 1e-4 * exact
