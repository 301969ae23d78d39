"""Levant's second-order exact differentiator, eq. (11): convergence, accuracy orders,
noise sensitivity, per-axis gains, both discretisations, and the paper's gains at 1 ms.

Timing convention (checked here): ``step(f(t_k), tau)`` returns the estimate of f, f',
f'' at t_k (the state reached at the sample instant), then advances the state to t_{k+1}.
Errors are measured against the exact derivatives at t_k.

Accuracy bounds have Levant's form |w_i - f^(i)| <= mu_i L tau^(3-i) with the stated mu.
For the plain ``euler`` discretisation the velocity additionally carries the Euler
truncation term of Livne & Levant (2014): w0 += tau v0 without the tau^2/2 w2 term
makes v0 track the forward difference (f(t+tau) - f(t))/tau = f' + tau f''/2 + ..., so
the velocity error is about max|f''| tau / 2 = O(tau), not O(L tau^2). The tests state it.
"""

from __future__ import annotations

import numpy as np
import pytest

from common.config import DifferentiatorConfig
from common.differentiator import LevantDifferentiator

TAU = 1e-3
L = 100.0
LEVANT = (9.3, 15.0, 110.0)  # (2 L^(1/3) ~ 9.28, 1.5 L^(1/2) = 15, 1.1 L = 110) for L = 100
PAPER = (45.0, 35.0, 120.0)
MU = (10.0, 10.0, 5.0)  # Levant's constants for the accuracy bound mu_i L tau^(3-i)


def make(gains, method="euler", n=1):
    l0, l1, l2 = gains
    return LevantDifferentiator(
        DifferentiatorConfig((l0,) * n, (l1,) * n, (l2,) * n, method)  # type: ignore[arg-type]
    )


def run(sig, T, tau=TAU, gains=LEVANT, method="euler", noise=0.0, seed=0):
    """Feed samples of sig[0] (+ uniform noise in [-noise, noise]); return t_k and |errors|."""
    f, df, ddf = sig
    d = make(gains, method)
    n = int(round(T / tau))
    t = np.arange(n + 1) * tau
    rng = np.random.default_rng(seed)
    samples = f(t) + noise * rng.uniform(-1.0, 1.0, size=n + 1)
    w = np.empty((n, 3))
    for k in range(n):
        w0, w1, w2 = d.step((float(samples[k]),), tau)
        w[k] = (w0[0], w1[0], w2[0])
    tn = t[:-1]
    exact = np.stack([f(tn), df(tn), ddf(tn)], axis=1)
    return tn, np.abs(w - exact), w


def sine(a, om, phase=0.0):
    return (
        lambda t: a * np.sin(om * t + phase),
        lambda t: a * om * np.cos(om * t + phase),
        lambda t: -a * om**2 * np.sin(om * t + phase),
    )


def poly():
    # f = 0.01 t^5 + 0.3 t - 0.2: |f'''| = 0.6 t^2 <= 15 < L on [0, 5]
    return (
        lambda t: 0.01 * t**5 + 0.3 * t - 0.2,
        lambda t: 0.05 * t**4 + 0.3 + 0 * t,
        lambda t: 0.2 * t**3,
    )


def summed():
    s1, s2 = sine(0.5, 3.0), sine(0.2, 5.0, 0.7)  # |f'''| <= 13.5 + 25 = 38.5 < L
    return (
        lambda t: s1[0](t) + s2[0](t) + 0.1 * t**2,
        lambda t: s1[1](t) + s2[1](t) + 0.2 * t,
        lambda t: s1[2](t) + s2[2](t) + 0.2 + 0 * t,
    )


def _max_abs(g, T=6.0):
    t = np.linspace(0, T, 20001)
    return float(np.max(np.abs(g(t))))


SIGNALS = {
    "sine": (sine(1.0, 4.0), 6.0),  # A w^3 = 64 < L
    "fast_sine": (sine(0.1, 9.0), 6.0),  # 72.9 < L
    "poly": (poly(), 5.0),  # |f'''| = 0.6 t^2 <= 15
    "sum": (summed(), 6.0),
}
CONVERGED_BY_S = 2.0  # finite-time convergence well within this (measured ~0.8 s)


@pytest.mark.parametrize("name", sorted(SIGNALS))
@pytest.mark.parametrize("method", ["euler", "taylor", "implicit"])
def test_finite_time_convergence_and_levant_accuracy(name, method):
    sig, T = SIGNALS[name]
    tn, err, _ = run(sig, T, method=method)
    after = tn > CONVERGED_BY_S
    bound = np.array([MU[0] * L * TAU**3, MU[1] * L * TAU**2, MU[2] * L * TAU])
    if method == "euler":
        bound[1] += 0.6 * _max_abs(sig[2], T) * TAU  # Euler truncation term, see module doc
    worst = err[after].max(axis=0)
    assert np.all(worst < bound), (worst, bound)
    # convergence, not luck: the errors early in the transient are far above the bound
    assert err[: int(0.05 / TAU), 1].max() > 10 * bound[1] or name == "poly"


def test_convergence_time_is_finite_and_short():
    """After a transient of well under a second the errors enter the accuracy band and stay."""
    tn, err, _ = run(SIGNALS["sine"][0], 6.0, method="taylor")
    band = np.array([MU[0] * L * TAU**3, MU[1] * L * TAU**2, MU[2] * L * TAU])
    for i in range(3):
        outside = np.nonzero(err[:, i] > band[i])[0]
        t_conv = tn[outside[-1]] if outside.size else 0.0
        assert t_conv < 1.5, (i, t_conv)


@pytest.mark.parametrize("method", ["taylor", "euler", "implicit"])
def test_accuracy_scales_with_tau(method):
    """Halving tau divides the errors by ~8, ~4, ~2 (Levant); Euler's velocity by ~2 only."""
    sig = sine(1.0, 4.0)
    worst = []
    for tau in (1e-3, 5e-4, 2.5e-4):
        tn, err, _ = run(sig, 4.0, tau=tau, method=method)
        worst.append(err[tn > 2.0].max(axis=0))
    worst = np.array(worst)
    expected = np.array([8.0, 2.0 if method == "euler" else 4.0, 2.0])
    if method == "implicit":  # once converged, w0 lands on each sample: no error to scale
        assert np.all(worst[:, 0] < 1e-12), worst[:, 0]
        worst, expected = worst[:, 1:], expected[1:]
    ratios = worst[:-1] / worst[1:]
    assert np.all(ratios > 0.7 * expected) and np.all(ratios < 1.4 * expected), ratios


@pytest.mark.parametrize("method", ["euler", "taylor", "implicit"])
def test_noise_sensitivity_orders(method):
    """Bounded noise eps: errors O(eps), O(eps^(2/3)), O(eps^(1/3)) once noise dominates."""
    sig = sine(1.0, 4.0)
    eps = np.array([3e-4, 1e-3, 3e-3, 1e-2])
    worst = []
    for e in eps:
        tn, err, _ = run(sig, 4.0, method=method, noise=e, seed=1234)
        worst.append(err[tn > 2.5].max(axis=0))
    worst = np.array(worst)
    slopes = np.polyfit(np.log(eps), np.log(worst), 1)[0]
    assert np.allclose(slopes, [1.0, 2.0 / 3.0, 1.0 / 3.0], atol=0.15), slopes
    # and O(): the constants stay moderate
    assert np.all(worst[:, 0] < 3.0 * eps)


def test_position_step_transient_and_reconvergence():
    """A 1 cm step of f: w0 follows, w1 and w2 jump but stay bounded, then reconverge."""
    d = make(LEVANT, "taylor")
    n_before, n_after = 500, 3000
    w = []
    for k in range(n_before + n_after):
        f = 0.0 if k < n_before else 0.01
        w.append([c[0] for c in d.step((f,), TAU)])
    w = np.array(w)
    post = w[n_before:]
    assert np.all(np.abs(w[:n_before]) < 1e-12)
    assert abs(post[-1, 0] - 0.01) < MU[0] * L * TAU**3
    assert np.max(np.abs(post[:, 1])) > 0.05  # a real transient
    assert np.max(np.abs(post[:, 1])) < 5.0 and np.max(np.abs(post[:, 2])) < 200.0
    late = post[int(2.0 / TAU) :]
    assert np.max(np.abs(late[:, 1])) < 1e-3 and np.max(np.abs(late[:, 2])) < 5 * 110 * TAU
    assert np.max(np.abs(late[:, 0] - 0.01)) < MU[0] * L * TAU**3


@pytest.mark.parametrize("method", ["euler", "taylor", "implicit"])
def test_per_axis_gains_equal_separate_differentiators(method):
    gains = [(9.3, 15.0, 110.0), (45.0, 35.0, 120.0), (20.0, 35.0, 120.0)]
    cfg = DifferentiatorConfig(
        tuple(g[0] for g in gains), tuple(g[1] for g in gains), tuple(g[2] for g in gains), method
    )
    vec = LevantDifferentiator(cfg)
    singles = [make(g, method) for g in gains]
    rng = np.random.default_rng(7)
    t = np.arange(2000) * TAU
    sig = np.stack([np.sin(3 * t), 0.3 * np.cos(2 * t), 0.1 * t], 1) + 1e-4 * rng.standard_normal(
        (2000, 3)
    )
    out_v, out_s = [], []
    for k in range(len(t)):
        out_v.append(np.array(vec.step(tuple(sig[k]), TAU)))
        per_axis = [s.step((float(sig[k, j]),), TAU) for j, s in enumerate(singles)]
        out_s.append(np.array([[per_axis[j][i][0] for j in range(3)] for i in range(3)]))
    out_v, out_s = np.array(out_v), np.array(out_s)
    np.testing.assert_array_equal(out_v, out_s)
    # gains are really per axis: swapping them changes the answer
    assert not np.allclose(out_v[:, :, 0], out_v[:, :, 1])
    sw = LevantDifferentiator(
        DifferentiatorConfig(cfg.lambda0[::-1], cfg.lambda1[::-1], cfg.lambda2[::-1], method)
    )
    res = np.array([sw.step(tuple(sig[k]), TAU) for k in range(len(t))])
    assert not np.allclose(res[:, 2, 0], out_v[:, 2, 0])


def test_taylor_and_euler_both_converge_and_differ():
    sig = sine(1.0, 4.0)
    _, e_eu, w_eu = run(sig, 4.0, method="euler")
    tn, e_ta, w_ta = run(sig, 4.0, method="taylor")
    after = tn > 2.0
    assert e_eu[after, 1].max() < 0.02 and e_ta[after, 1].max() < 0.002
    assert e_ta[after, 1].max() < 0.5 * e_eu[after, 1].max()  # Taylor term removes O(tau)
    assert not np.allclose(w_eu, w_ta)


def test_reset_restarts_on_next_input():
    d = make(LEVANT)
    for k in range(100):
        d.step((0.1 * k * TAU,), TAU)
    d.reset()
    w0, w1, w2 = d.step((0.5,), TAU)
    assert abs(w0[0] - 0.5) < 1e-12 and w1 == (0.0,) and w2 == (0.0,)


@pytest.mark.parametrize("tau", [1e-3, 5e-4])
def test_paper_gains_ramp_acceleration_bias(tau):
    """Paper gains (45, 35, 120) at 1 ms on a ramp f = 0.1 t (f'' = 0).

    In continuous time the differentiator is exact on a ramp after convergence. With
    explicit Euler at tau = 1 ms, lambda0 = 45 is large: the position loop's discrete gain
    lambda0 |e|^(-1/3) tau reaches O(1) at the error level e ~ (lambda0 tau)^3 ~ 1e-4 m
    at which the higher loops settle, so the discrete limit cycle is not the small
    homogeneous one; the sign term of w2 then chatters with an amplitude of several
    lambda2 tau (measured ~12 lambda2 tau), and it does not shrink relative to lambda2 tau
    when tau is halved. With Levant's gains for L = 100 the same ramp gives ~2 lambda2 tau.
    We assert the acceleration error is nonzero (above lambda2 tau) and bounded
    (below 30 lambda2 tau), and several times that of the Levant gains.
    """
    ramp = (lambda t: 0.1 * t, lambda t: 0.1 + 0 * t, lambda t: 0 * t)
    tn, err, w = run(ramp, 4.0, tau=tau, gains=PAPER)
    after = tn > 2.0
    a_err = err[after, 2].max()
    l2t = PAPER[2] * tau
    assert l2t < a_err < 30 * l2t, a_err / l2t
    assert abs(np.mean(w[after, 2])) < a_err  # the error is mostly chatter around f''
    assert err[after, 1].max() < 0.05  # velocity still usable (m/s)
    _, err_l, _ = run(ramp, 4.0, tau=tau, gains=LEVANT)
    assert a_err > 3 * err_l[tn > 2.0, 2].max()


# --------------------------------------------------------------------------- implicit


def _implicit_on(f, T=4.0, gains=PAPER):
    d = make(gains, "implicit")
    n = int(round(T / TAU))
    t = np.arange(n) * TAU
    w = np.array([[x[0] for x in d.step((float(f(tk)),), TAU)] for tk in t])
    return t, w


@pytest.mark.parametrize(
    "coeffs", [(0.3, 0.0, 0.0), (0.1, 0.25, 0.0), (-0.2, 0.05, 0.4)], ids=["const", "ramp", "quad"]
)
def test_implicit_is_exact_on_polynomials_up_to_degree_two(coeffs):
    """After convergence the implicit step reproduces f, f', f'' of a quadratic exactly
    (to rounding), with the paper's gains: the Taylor prediction is exact on it and the
    set-valued sign then stays inside (-1, 1). The explicit methods are not (their
    velocity is biased or their acceleration chatters at lambda2 tau).
    """
    c0, c1, c2 = coeffs
    t, w = _implicit_on(lambda tk: c0 + c1 * tk + 0.5 * c2 * tk * tk)
    after = t > 1.0
    exact = np.stack([c0 + c1 * t + 0.5 * c2 * t * t, c1 + c2 * t, c2 + 0 * t], axis=1)
    err = np.abs(w[after] - exact[after]).max(axis=0)
    assert np.all(err < [1e-12, 1e-8, 1e-5]), err
    _, err_e, _ = run(
        (lambda x: c0 + c1 * x + 0.5 * c2 * x * x, lambda x: c1 + c2 * x, lambda x: c2 + 0 * x),
        4.0,
        gains=PAPER,
        method="euler",
    )
    if c1 or c2:  # (on a constant the explicit step settles too)
        assert err_e[3000:, 2].max() > 0.1  # the explicit acceleration chatters, ~lambda2 tau


@pytest.mark.parametrize("signal", ["const", "ramp"])
def test_implicit_outputs_do_not_chatter(signal):
    """On a constant and on a ramp the estimates settle and stay: no sample-to-sample
    flips of the acceleration (explicit Euler flips it by 2 lambda2 tau = 0.24 m/s^2).
    """
    f = (lambda tk: 0.05) if signal == "const" else (lambda tk: 0.05 + 0.02 * tk)
    t, w = _implicit_on(f)
    after = t > 1.0
    assert np.abs(np.diff(w[after, 2])).max() < 1e-9
    assert np.abs(np.diff(w[after, 1])).max() < 1e-9


def test_implicit_against_explicit_on_the_paper_gains():
    """On every signal of this file, with the paper's gains at 1 ms, the implicit
    velocity and acceleration errors are far below the explicit ones.
    """
    for name, (sig, T) in SIGNALS.items():
        errs = {m: run(sig, T, gains=PAPER, method=m)[1] for m in ("euler", "taylor", "implicit")}
        after = slice(int(CONVERGED_BY_S / TAU), None)
        rms = {m: np.sqrt(np.mean(e[after] ** 2, axis=0)) for m, e in errs.items()}
        for m in ("euler", "taylor"):
            assert np.all(rms["implicit"][1:] < 0.2 * rms[m][1:]), (name, m, rms)


def test_implicit_cubic_root_is_the_positive_root():
    from common.differentiator import _cubic_root

    rng = np.random.default_rng(7)
    for _ in range(500):
        a, b = rng.uniform(0, 0.1), rng.uniform(0, 1e-2)
        c = -(10.0 ** rng.uniform(-15, 0))
        u = _cubic_root(a, b, c)
        assert u > 0 and abs(((u + a) * u + b) * u + c) <= 1e-12 * max(1.0, -c)


def test_substeps_of_one_is_euler_and_implicit_refuses_them():
    sig = sine(1.0, 4.0)
    _, _, w1 = run(sig, 1.0)
    d = LevantDifferentiator(
        DifferentiatorConfig((LEVANT[0],), (LEVANT[1],), (LEVANT[2],), substeps=1)
    )
    w2 = np.array(
        [[x[0] for x in d.step((float(sig[0](tk)),), TAU)] for tk in np.arange(1000) * TAU]
    )
    assert np.array_equal(w1, w2)
    with pytest.raises(ValueError, match="substeps"):
        LevantDifferentiator(DifferentiatorConfig(method="implicit", substeps=4))
    # more sub-steps: the same signal, smaller explicit chatter of the acceleration
    d10 = LevantDifferentiator(DifferentiatorConfig((45.0,), (35.0,), (120.0,), substeps=10))
    w10 = np.array(
        [[x[0] for x in d10.step((float(sig[0](tk)),), TAU)] for tk in np.arange(3000) * TAU]
    )
    d1 = make(PAPER)
    w1p = np.array(
        [[x[0] for x in d1.step((float(sig[0](tk)),), TAU)] for tk in np.arange(3000) * TAU]
    )
    assert np.std(np.diff(w10[2000:, 2])) < 0.5 * np.std(np.diff(w1p[2000:, 2]))
