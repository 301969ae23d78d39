"""Passivity analysis, eq. (34)-(37), against closed forms computed here by hand."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

from common import passivity as P
from common.config import ChannelConfig, LinkConfig, ScenarioConfig

# A hand-made axis: (37)'s peak 4 Bm / Bs = 4 * 1500 / 500 = 12 lies between
# (kf - kp)^2 = 2.89 and (kf + kp)^2 = 13.69, so (36) holds in a band only.
MM, BM, KM, MS, BS, KS, KF, KP = 0.01, 1500.0, 0.0, 10.0, 500.0, 300.0, 1.0, 2.7


def scenario(td_m2s: float = 0.0, td_s2m: float | None = None, **master: object) -> ScenarioConfig:
    """Paper defaults with the given constant delays and master overrides."""
    base = ScenarioConfig()
    channel = ChannelConfig(
        m2s=LinkConfig(delay_s=td_m2s),
        s2m=LinkConfig(delay_s=td_m2s if td_s2m is None else td_s2m),
    )
    return dataclasses.replace(
        base, channel=channel, master=dataclasses.replace(base.master, **master)
    )


def lhs_by_hand(w: np.ndarray, bm: float, ms: float, bs: float, ks: float) -> np.ndarray:
    """Eq. (37) left side, written out independently of the module."""
    return 4 * bm * bs * w**2 / ((ks - ms * w**2) ** 2 + (bs * w) ** 2)


# --------------------------------------------------------------------------- (37)


@pytest.mark.parametrize(
    ("bm", "ms", "bs", "ks"),
    [(1.0, 10.0, 500.0, 300.0), (3.0, 2.0, 7.0, 50.0), (0.5, 1.0, 1.0, 4.0)],
)
def test_lhs37_peaks_at_sqrt_ks_over_ms_with_value_4bm_over_bs(bm, ms, bs, ks):
    w_star = math.sqrt(ks / ms)
    assert P.peak_37(bm, ms, bs, ks) == pytest.approx((4 * bm / bs, w_star), rel=1e-12)
    assert P.lhs_37(np.array([w_star]), bm, ms, bs, ks)[0] == pytest.approx(4 * bm / bs, rel=1e-12)
    near = w_star * np.array([0.99, 1.01, 0.5, 2.0])
    assert np.all(P.lhs_37(near, bm, ms, bs, ks) < 4 * bm / bs)
    w = np.logspace(-3, 4, 20001)
    values = P.lhs_37(w, bm, ms, bs, ks)
    np.testing.assert_allclose(values, lhs_by_hand(w, bm, ms, bs, ks), rtol=1e-12)
    assert w[np.argmax(values)] == pytest.approx(w_star, rel=2e-3)
    assert values.max() <= 4 * bm / bs * (1 + 1e-12)


def test_required_and_condition_35_closed_forms():
    assert P.required_37(1.0, 2.7) == pytest.approx(3.7**2)
    w = np.array([0.1, 5.0, 40.0])
    expected = BS * w**2 / ((KS - MS * w**2) ** 2 + (BS * w) ** 2)
    np.testing.assert_allclose(P.condition_35(w, MS, BS, KS), expected, rtol=1e-12)


def test_37_holds_on_a_band_grid_for_large_bm_and_fails_for_small_bm():
    # Bm = 1e5: lhs >= 13.69 where 4e5*500 w^2 >= 13.69 ((300-10w^2)^2 + 2.5e5 w^2),
    # about 0.08 .. 380 rad/s; a grid inside that band satisfies (37) at every point.
    band = np.logspace(-1, 2, 500)
    big = P.analyse_axis("x", P.AxisParameters(MM, 1e5, KM, MS, BS, KS, KF, KP), band, 0.0)
    assert big.holds and big.peak_holds and big.margin == pytest.approx(4e5 / 500 - 13.69)
    assert big.min_lhs >= 13.69
    small = P.analyse_axis("x", P.AxisParameters(MM, 1.0, KM, MS, BS, KS, KF, KP), band, 0.0)
    assert not small.holds and not small.peak_holds and small.margin < 0


def test_37_for_all_omega_cannot_hold_on_a_wide_grid_even_when_the_peak_clears_it():
    # lhs(0) = 0 and lhs -> 0 at high frequency: "for all w >= 0" always fails.
    params = P.AxisParameters(MM, 1e5, KM, MS, BS, KS, KF, KP)
    r = P.analyse_axis("x", params, P.default_grid(), 0.0)
    assert r.peak_holds and r.margin > 0
    assert not r.holds
    assert r.min_lhs < 0.01 * r.required


# --------------------------------------------------------------------------- (36)


def test_36_with_zero_delay_is_lhs_minus_kf_minus_kp_squared():
    w = np.logspace(-2, 3, 300)
    got = P.condition_36(w, BM, MS, BS, KS, KF, KP, 0.0)
    np.testing.assert_allclose(got, lhs_by_hand(w, BM, MS, BS, KS) - (KF - KP) ** 2, atol=1e-12)
    delayed = P.condition_36(w, BM, MS, BS, KS, KF, KP, 0.3)
    expected = lhs_by_hand(w, BM, MS, BS, KS) - KF**2 - KP**2 + 2 * KF * KP * np.cos(0.6 * w)
    np.testing.assert_allclose(delayed, expected, atol=1e-12)


def test_band_edges_match_roots_of_the_closed_form_within_grid_resolution():
    # Td = 0: lhs = c with c = (kf-kp)^2 is, in u = w^2,
    # c Ms^2 u^2 + (c Bs^2 - 2 c Ks Ms - 4 Bm Bs) u + c Ks^2 = 0.
    c = (KF - KP) ** 2
    roots_u = np.roots([c * MS**2, c * BS**2 - 2 * c * KS * MS - 4 * BM * BS, c * KS**2])
    lo, hi = np.sort(np.sqrt(roots_u.real))
    grid = np.logspace(-3, 4, 4001)
    r = P.analyse_axis("x", P.AxisParameters(MM, BM, KM, MS, BS, KS, KF, KP), grid, 0.0)
    assert len(r.band_rad_s) == 1
    step = 10 ** (7 / 4000) - 1  # relative spacing of the grid
    assert r.band_rad_s[0][0] == pytest.approx(lo, rel=step)
    assert r.band_rad_s[0][1] == pytest.approx(hi, rel=step)
    assert r.direct_band_rad_s[0] == pytest.approx(r.band_rad_s[0], rel=step)


def test_band_with_delay_is_cut_by_the_cosine_and_never_reaches_high_frequency():
    td = 0.05
    params = P.AxisParameters(MM, BM, KM, MS, BS, KS, KF, KP)
    r = P.analyse_axis("x", params, P.default_grid(td), td)
    assert r.band_rad_s, "peak 12 > (kf-kp)^2, so (36) holds near w* for a short delay"
    for lo, hi in r.band_rad_s:
        for edge in (lo, hi):
            f = lambda w: P.condition_36(np.array([w]), BM, MS, BS, KS, KF, KP, td)[0]  # noqa: E731
            assert abs(f(edge)) < 1e-6
            assert f(edge * (1 - 1e-4)) * f(edge * (1 + 1e-4)) < 0
    # At w = k pi / Td (cos(2 Td w) = 1 ... -1 alternate) with w large, lhs ~ 0 and the
    # left side is -(kf+kp)^2 at odd multiples of pi/(2 Td): (36) fails there.
    w_bad = (2 * 200 + 1) * math.pi / (2 * td)
    assert P.condition_36(np.array([w_bad]), BM, MS, BS, KS, KF, KP, td)[0] < -13.6
    assert max(hi for _, hi in r.band_rad_s) < 1e3


# --------------------------------------------------------------------------- H(s)


def test_hybrid_matrix_entries_equal_the_formulas():
    w = np.array([0.3, 2.0, 17.0])
    s = 1j * w
    mm, bm, km, t1, t2 = 0.02, 3.0, 40.0, 0.2, 0.7
    h = P.hybrid_matrix(w, P.AxisParameters(mm, bm, km, MS, BS, KS, KF, KP), t1, t2)
    assert h.shape == (3, 2, 2) and h.dtype == complex
    np.testing.assert_allclose(h[:, 0, 0], mm * s + bm + km / s, rtol=1e-13)
    np.testing.assert_allclose(h[:, 0, 1], -KF * np.exp(-t2 * s), rtol=1e-13)
    np.testing.assert_allclose(h[:, 1, 0], KP * np.exp(-t1 * s), rtol=1e-13)
    np.testing.assert_allclose(h[:, 1, 1], s / (MS * s**2 + BS * s + KS), rtol=1e-13)
    sym = P.hybrid_matrix(w, P.AxisParameters(mm, bm, km, MS, BS, KS, KF, KP), t1)
    np.testing.assert_allclose(sym[:, 0, 1], -KF * np.exp(-t1 * s), rtol=1e-13)


def test_direct_hermitian_check_equals_36_on_the_axis_whatever_km_and_mm():
    w = np.logspace(-2, 3, 2000)
    for mm, km, td in [(0.01, 0.0, 0.0), (0.5, 200.0, 0.0), (0.01, 50.0, 0.4), (2.0, 1e3, 1.0)]:
        h = P.hybrid_matrix(w, P.AxisParameters(mm, BM, km, MS, BS, KS, KF, KP), td)
        re11, re22, margin = P.hermitian_minors(h)
        np.testing.assert_allclose(re11, BM, rtol=1e-12)  # Km/s and Mm s are imaginary on s=jw
        np.testing.assert_allclose(re22, P.condition_35(w, MS, BS, KS), rtol=1e-10, atol=1e-15)
        printed = P.condition_36(w, BM, MS, BS, KS, KF, KP, td)
        np.testing.assert_allclose(margin, printed, rtol=1e-10, atol=1e-9)
    # Zero delay: the cross term is (kp - kf)^2, i.e. the sign of h12 is -kf as printed.
    h0 = P.hybrid_matrix(w, P.AxisParameters(MM, BM, KM, MS, BS, KS, KF, KP), 0.0)
    np.testing.assert_allclose(
        P.hermitian_minors(h0)[2], lhs_by_hand(w, BM, MS, BS, KS) - (KP - KF) ** 2, atol=1e-9
    )


def test_asymmetric_delays_give_36_with_the_mean_delay():
    w = np.logspace(-2, 2, 500)
    h = P.hybrid_matrix(w, P.AxisParameters(MM, BM, KM, MS, BS, KS, KF, KP), 0.1, 0.5)
    np.testing.assert_allclose(
        P.hermitian_minors(h)[2], P.condition_36(w, BM, MS, BS, KS, KF, KP, 0.3), atol=1e-9
    )
    assert P.scenario_delay_s(scenario(0.1, 0.5)) == pytest.approx(0.3)
    assert P.scenario_delay_s(scenario(0.25)) == 0.25
    unknown = LinkConfig(model="unknown", range_s=(0.2, 0.6))
    assert P.link_delay_s(unknown) == pytest.approx(0.4)


def test_off_axis_re_h11_includes_km_and_mm_and_exceeds_bm():
    sigma, w = 0.5, np.array([0.5, 3.0])
    s = sigma + 1j * w
    mm, km = 0.02, 40.0
    h = P.hybrid_matrix_s(s, P.AxisParameters(mm, BM, km, MS, BS, KS, KF, KP), 0.2)
    expected = BM + sigma * (mm + km / np.abs(s) ** 2)
    np.testing.assert_allclose(h[:, 0, 0].real, expected, rtol=1e-12)
    assert np.all(np.abs(h[:, 0, 1]) < KF)  # |e^{-Td s}| < 1 in the open RHS


# --------------------------------------------------------------------------- paper gains


@pytest.mark.parametrize("td", [0.0, 1.0])
def test_paper_gains_fail_36_and_37_on_every_axis(td):
    # By hand: Bm = 1, Bs = (500, 150, 180): peaks 4/500, 4/150, 4/180 at sqrt(300/10);
    # required (1 + 2.7)^2 = 13.69. Every peak is below (kf - kp)^2 = 2.89, the least
    # the right of (36) can be (cos = 1), so (36) holds nowhere for any Td.
    expected_peak = {"x": 4 / 500, "y": 4 / 150, "z": 4 / 180}
    assert max(expected_peak.values()) < (1.0 - 2.7) ** 2
    results = P.analyse(scenario(td))
    assert [r.axis for r in results] == ["x", "y", "z"]
    for r in results:
        assert r.td_s == td
        assert r.bm_positive and r.cond35_holds
        assert r.max_lhs == pytest.approx(expected_peak[r.axis], rel=1e-12)
        assert r.argmax_rad_s == pytest.approx(math.sqrt(30.0))
        assert r.grid_max_lhs == pytest.approx(expected_peak[r.axis], rel=1e-4)
        assert r.required == pytest.approx(13.69)
        assert r.margin == pytest.approx(expected_peak[r.axis] - 13.69)
        assert not r.holds and not r.peak_holds
        assert r.band_rad_s == [] and r.direct_band_rad_s == []
        assert r.max_abs_difference < 1e-9


def test_bm_needed_for_the_peak_to_clear_37_with_paper_slave_gains():
    # 4 Bm / Bs >= 13.69  <=>  Bm >= 13.69 Bs / 4: 1711.25, 513.375, 616.05 N s/m.
    need = tuple(13.69 * bs / 4 for bs in (500.0, 150.0, 180.0))
    above = P.analyse(scenario(0.0, damping_n_s_per_m=tuple(b * 1.001 for b in need)))
    below = P.analyse(scenario(0.0, damping_n_s_per_m=tuple(b * 0.999 for b in need)))
    assert all(r.peak_holds for r in above) and not any(r.peak_holds for r in below)


# --------------------------------------------------------------------------- output


def test_to_json_table_and_plot(tmp_path):
    config = scenario(0.05, damping_n_s_per_m=(1500.0, 1.0, 1.0))
    results = P.analyse(config)
    data = P.to_json(results)
    assert set(data) == {"x", "y", "z"}
    for key in ("max_lhs", "required", "holds", "band_rad_s", "argmax_rad_s", "margin"):
        assert key in data["x"]
    assert json.loads(json.dumps(data)) == data
    assert type(data["x"]["holds"]) is bool and type(data["x"]["max_lhs"]) is float
    assert data["x"]["band_rad_s"] and data["y"]["band_rad_s"] == []
    table = P.format_table(results)
    lines = table.splitlines()
    assert lines[0].startswith("axis") and [ln.split()[0] for ln in lines[2:5]] == ["x", "y", "z"]
    assert "none" in lines[3] and "12" in lines[2]
    png = P.plot(results, config, tmp_path / "figs" / "passivity.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000
