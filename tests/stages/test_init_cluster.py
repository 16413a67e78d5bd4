"""init-cluster: synthetic peak streams with known truth, bad inputs, and real two-source recordings."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
import soundfile as sf
from hypothesis import given, settings
from hypothesis import strategies as st

from soundservo.errors import BadInput
from soundservo.log.records import Message, TdoaInit, TdoaPeaks
from soundservo.stages.base import run_stage
from soundservo.stages.init_cluster import (
    InitClusterConfig,
    InitClusterStage,
    VoiceListener,
    best_set,
    cluster_peaks,
    coactivity,
    evidence,
    init_cluster,
)
from soundservo.stages.init_cluster.constants import RANK_WEIGHT
from soundservo.stages.init_cluster.turn import turned
from soundservo.stages.tdoa import TdoaConfig, tdoa_of_signal

RATE = 16000.0
A = 0.31 / 343.0
SAMPLE = 1.0 / RATE
DATA = Path(__file__).resolve().parents[2] / "data" / "multi_ssl"


def _window(i: int, tdoa: list[float], rng: np.random.Generator | None = None) -> TdoaPeaks:
    score = np.linspace(1.0, 0.5, len(tdoa)) if tdoa else []
    return TdoaPeaks(stamp=(i + 1) * 53_125_000, tdoa=tdoa, score=score, a=A, energy=1e-3)


def still_scene(
    n: int,
    sources: list[float],
    *,
    presence: float = 0.8,
    jitter: float = 0.2,
    spurious: int = 3,
    zero_artefact: bool = True,
    seed: int = 0,
) -> list[TdoaPeaks]:
    """N windows of a still scene: each source present with `presence`, jittered by `jitter` samples,
    `spurious` random peaks uniform in [-A, A], and (optionally) the artefact at exactly 0 in every
    window; the peaks of a window in a random order (rank is not a reliable cue alone)."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        peaks = [s + rng.normal(0, jitter * SAMPLE) for s in sources if rng.random() < presence]
        peaks += list(rng.uniform(-A, A, spurious))
        order = rng.permutation(len(peaks))
        ranked = [peaks[j] for j in order]
        if zero_artefact:
            ranked.insert(int(rng.integers(0, len(ranked) + 1)), 0.0)
        out.append(_window(i, ranked))
    return out


def test_two_sources_among_spurious_peaks_and_the_zero_artefact() -> None:
    truth = [-5.3 * SAMPLE, 7.6 * SAMPLE]
    init = init_cluster(still_scene(40, truth), InitClusterConfig(sources=2))
    # Jitter 0.2 samples over ~32 members: the mean is within 0.2 / sqrt(32) * 4 = 0.15 samples.
    np.testing.assert_allclose(init.tdoa, truth, atol=0.15 * SAMPLE)
    assert init.windows == 40 and not init.desired
    assert np.all((init.frequency > 0.6) & (init.frequency <= 1.0))
    # Ranks are random among the ~6 peaks of a window, so the mean rank is near (6 - 1) / 2.
    assert np.all(np.abs(init.mean_rank - 2.5) < 0.8)


def test_zero_artefact_is_excluded_by_default_and_kept_on_request() -> None:
    peaks = still_scene(40, [-5.3 * SAMPLE, 7.6 * SAMPLE], seed=3)
    clusters = cluster_peaks(peaks, InitClusterConfig(sources=2))
    zero = [c for c in clusters if c.artefact]
    # The artefact is in every window, so it is the most frequent cluster; it is still not chosen.
    assert len(zero) == 1 and zero[0].tdoa == 0.0 and zero[0].frequency == 1.0
    assert 0.0 not in init_cluster(peaks, InitClusterConfig(sources=2)).tdoa
    kept = init_cluster(peaks, InitClusterConfig(sources=3, zero="keep"))
    assert kept.tdoa[1] == 0.0 and kept.frequency[1] == 1.0


def test_fewer_consistent_clusters_than_k_says_what_was_found() -> None:
    peaks = still_scene(40, [7.6 * SAMPLE], spurious=2, seed=1)
    found = r"^1 consistent TDOA in 40 windows \(\+4[67]\d\.\d us\); is the second source playing\?"
    with pytest.raises(BadInput, match=found):
        init_cluster(peaks, InitClusterConfig(sources=2))
    with pytest.raises(BadInput, match="excluded as an artefact"):
        init_cluster(peaks, InitClusterConfig(sources=2))


def test_empty_windows_count_as_windows_without_peaks() -> None:
    full = still_scene(20, [3.0 * SAMPLE], presence=1.0, spurious=0, zero_artefact=False)
    gated = [_window(20 + i, []) for i in range(20)]
    init = init_cluster(full + gated, InitClusterConfig(sources=1))
    assert init.windows == 40 and init.frequency[0] == 0.5 and init.stamp == gated[-1].stamp
    with pytest.raises(BadInput, match="0 consistent TDOAs in 40 windows"):
        init_cluster(full + gated, InitClusterConfig(sources=1, min_frequency=0.6))
    with pytest.raises(BadInput, match="all 20 windows are empty"):
        init_cluster(gated, InitClusterConfig(sources=1))


def test_more_frequent_beats_better_ranked_as_documented() -> None:
    # Cluster P: rank 0 in 50 % of windows (score 0.5); Q: rank 1 in every window (1 / 1.5 = 0.67).
    peaks = [_window(i, [2 * SAMPLE, -6 * SAMPLE] if i % 2 else [9 * SAMPLE, -6 * SAMPLE]) for i in range(40)]
    best = cluster_peaks(peaks, InitClusterConfig(weighting="rank"))
    assert RANK_WEIGHT == 0.5 and best[0].tdoa == -6 * SAMPLE and best[0].score == pytest.approx(1 / 1.5)
    assert [c.score for c in best[1:3]] == pytest.approx([0.5, 0.5])  # P and its twin at +9, rank 0
    assert init_cluster(peaks, InitClusterConfig(weighting="rank")).tdoa[0] == -6 * SAMPLE


def test_score_weighting_prefers_strong_peaks_and_sums_the_scores() -> None:
    """weighting="score": a cluster's score is its members' summed GCC-PHAT scores over N. Q (-6) is
    in every window with score 0.3 (cluster score 0.3); P (+4) in about 60 % of the windows with score
    0.8 (about 0.48): P wins, while the paper's rank weighting prefers the ever-present Q."""
    rng = np.random.default_rng(5)
    peaks = []
    for i in range(100):
        taus, scores = [-6 * SAMPLE], [0.3]
        if rng.random() < 0.6:
            taus, scores = [4 * SAMPLE, -6 * SAMPLE], [0.8, 0.3]
        peaks.append(TdoaPeaks(stamp=(i + 1) * 53_125_000, tdoa=taus, score=scores, a=A, energy=1e-3))
    clusters = cluster_peaks(peaks, InitClusterConfig(weighting="score"))
    present = np.mean([p.tdoa.size == 2 for p in peaks])
    assert clusters[0].tdoa == 4 * SAMPLE and clusters[0].score == pytest.approx(0.8 * present)
    assert clusters[1].tdoa == -6 * SAMPLE and clusters[1].score == pytest.approx(0.3)
    assert cluster_peaks(peaks, InitClusterConfig(weighting="rank"))[0].tdoa == -6 * SAMPLE
    with pytest.raises(BadInput, match="weighting"):
        InitClusterConfig(weighting="votes")  # type: ignore[arg-type]


def reverberant_pair(n: int, seed: int) -> tuple[list[TdoaPeaks], dict[str, float]]:
    """Two still sources with their own activity and a strong reflection of the first (the first step's
    trap in a reverberant room): S1 at -6 samples active in ~90 % of the windows (score ~0.6), its
    reflection at +8 present exactly when S1 is (score ~0.45), S2 at +2 active in ~50 % of the windows
    independently of S1 (score ~0.5), and two random weak peaks per window; best score first."""
    rng = np.random.default_rng(seed)
    where = {"s1": -6 * SAMPLE, "reflection": 8 * SAMPLE, "s2": 2 * SAMPLE}
    out = []
    for i in range(n):
        peaks = list(zip(rng.uniform(-A, A, 2), rng.uniform(0.1, 0.25, 2), strict=True))
        if rng.random() < 0.9:
            peaks += [(where["s1"], 0.6 + rng.normal(0, 0.05)), (where["reflection"], 0.45 + rng.normal(0, 0.05))]
        if rng.random() < 0.5:
            peaks.append((where["s2"], 0.5 + rng.normal(0, 0.05)))
        peaks.sort(key=lambda p: -p[1])
        out.append(TdoaPeaks((i + 1) * 53_125_000, [p[0] for p in peaks], [p[1] for p in peaks], A, 1e-3))
    return out, where


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_coactivity_does_not_take_a_sources_reflection_for_the_second_source(seed: int) -> None:
    """The reflection is more frequent and better ranked than S2, so the paper's choice (either
    weighting) takes S1 + its reflection; the reflection rises and falls with S1 (rank correlation
    ~1), S2 does not (~0), so the co-activity choice takes S1 + S2."""
    peaks, where = reverberant_pair(60, seed)
    wrong, right = sorted([where["s1"], where["reflection"]]), sorted([where["s1"], where["s2"]])
    for weighting in ("rank", "score"):
        best = InitClusterConfig(sources=2, windows=60, selection="best", weighting=weighting)  # type: ignore[arg-type]
        np.testing.assert_allclose(init_cluster(peaks, best).tdoa, wrong, atol=0.3 * SAMPLE)
        coact = InitClusterConfig(sources=2, windows=60, selection="coactivity", weighting=weighting)  # type: ignore[arg-type]
        np.testing.assert_allclose(init_cluster(peaks, coact).tdoa, right, atol=0.3 * SAMPLE)
    # One source: both selections take the best-scored cluster.
    one = [init_cluster(peaks, InitClusterConfig(sources=1, selection=s)).tdoa for s in ("best", "coactivity")]  # type: ignore[arg-type]
    assert one[0] == one[1] and abs(one[0][0] - where["s1"]) < 0.3 * SAMPLE


def loud_and_steady(n: int, seed: int) -> tuple[list[TdoaPeaks], dict[str, float]]:
    """A loud intermittent source S1 (-6 samples, in the loud half of the windows: the energy follows
    it), a steady one S2 (+2) whose peak gives way when S1 is loud (in 95 % of the quiet windows,
    score ~0.3), and a reflection family R (+8, score ~0.6) in a random 75 % of all windows, its
    evidence uncorrelated with S1's and with the energy (paper-b's trap at its start pose)."""
    rng = np.random.default_rng(seed)
    where = {"s1": -6 * SAMPLE, "reflection": 8 * SAMPLE, "s2": 2 * SAMPLE}
    out = []
    for i in range(n):
        loud = rng.random() < 0.5
        peaks = list(zip(rng.uniform(-A, A, 2), rng.uniform(0.05, 0.15, 2), strict=True))
        if loud:
            peaks.append((where["s1"], 0.6 + rng.normal(0, 0.03)))
        elif rng.random() < 0.95:
            peaks.append((where["s2"], 0.3 + rng.normal(0, 0.03)))
        if rng.random() < 0.75:
            peaks.append((where["reflection"], 0.6 + rng.normal(0, 0.03)))
        peaks.sort(key=lambda p: -p[1])
        energy = (10.0 if loud else 1.0) * 1e-3 * rng.uniform(0.8, 1.25)
        out.append(TdoaPeaks((i + 1) * 53_125_000, [p[0] for p in peaks], [p[1] for p in peaks], A, energy))
    return out, where


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_energy_cue_tells_a_reflection_family_from_the_second_source(seed: int) -> None:
    """Without the energy cue the co-activity choice takes S1 + R (R is far more direct-looking than S2
    and not co-active with S1); S1's evidence follows the energy (eta ~ +1), S2's gives way (eta < 0),
    R's does neither (eta ~ 0), so with it the choice is S1 + S2. With a constant energy the cue is inert."""
    peaks, where = loud_and_steady(150, seed)
    wrong, right = sorted([where["s1"], where["reflection"]]), sorted([where["s1"], where["s2"]])
    off, on = InitClusterConfig(sources=2), InitClusterConfig(sources=2, energy_contrast=1.0)  # off by default
    np.testing.assert_allclose(init_cluster(peaks, off).tdoa, wrong, atol=0.3 * SAMPLE)
    np.testing.assert_allclose(init_cluster(peaks, on).tdoa, right, atol=0.3 * SAMPLE)
    flat = [TdoaPeaks(p.stamp, p.tdoa, p.score, p.a, 1e-3) for p in peaks]
    np.testing.assert_array_equal(init_cluster(flat, on).tdoa, init_cluster(flat, off).tdoa)
    with pytest.raises(BadInput, match="energy_contrast"):
        InitClusterConfig(energy_contrast=float("nan"))


@settings(max_examples=40, deadline=None)
@given(
    rows=st.integers(2, 5),
    n=st.integers(3, 40),
    levels=st.integers(1, 4),
    seed=st.integers(0, 2**31),
)
def test_coactivity_is_spearmans_rank_correlation(rows: int, n: int, levels: int, seed: int) -> None:
    """Against scipy's Spearman correlation (average ranks for ties, which the zeros of absent peaks
    make common); a constant series correlates 0 with everything (and 1 with itself)."""
    from scipy.stats import spearmanr

    x = np.random.default_rng(seed).integers(0, levels + 1, (rows, n)) / levels
    rho = coactivity(x)
    for i in range(rows):
        for j in range(rows):
            if i == j:
                assert rho[i, j] == 1.0
            elif np.ptp(x[i]) == 0 or np.ptp(x[j]) == 0:
                assert rho[i, j] == 0.0
            else:
                assert rho[i, j] == pytest.approx(spearmanr(x[i], x[j]).statistic, abs=1e-12)


def test_evidence_is_the_nearest_member_score_per_window() -> None:
    """Brute force: in each window, the score of the peak nearest the centre within the threshold."""
    peaks, _ = reverberant_pair(30, 7)
    peaks[4] = TdoaPeaks(peaks[4].stamp, [], [], A)  # a gated window has no evidence
    centres = np.array([-6, 2, 8, 0.4]) * SAMPLE
    got = evidence(peaks, centres, SAMPLE)
    for w, p in enumerate(peaks):
        for c, centre in enumerate(centres):
            d = np.abs(p.tdoa - centre)
            want = p.score[np.argmin(d)] if d.size and d.min() <= SAMPLE else 0.0
            assert got[c, w] == want


@pytest.mark.parametrize(
    ("config", "message"),
    [
        (dict(selection="loudest"), "^selection must be 'best' or 'coactivity' or 'anchored', got 'loudest'$"),
        (dict(candidates=0), "^candidates must be >= 1, got 0$"),
        (dict(multi_windows=0), "^multi_windows must be >= 1, got 0$"),
        (dict(sources=0), "^sources must be >= 1, got 0$"),
        (dict(sources=4), "more than the 3 peaks per window"),
    ],
)
def test_bad_k(config: dict, message: str) -> None:
    peaks = [_window(i, [1e-4, -1e-4, 3e-4]) for i in range(5)]
    with pytest.raises(BadInput, match=message):
        init_cluster(peaks, InitClusterConfig(**config))


def test_stage_emits_once_after_n_windows_or_at_finish() -> None:
    peaks = still_scene(50, [2.5 * SAMPLE], seed=2)
    msgs = [Message("/tdoa/peaks", p.stamp, p) for p in peaks]
    out = list(run_stage(InitClusterStage(InitClusterConfig(windows=40)), msgs))
    assert len(out) == 1 and out[0].topic == "/tdoa/init" and out[0].log_time == peaks[39].stamp
    assert isinstance(out[0].record, TdoaInit) and out[0].record.windows == 40
    short = list(run_stage(InitClusterStage(InitClusterConfig(windows=400, desired=True)), msgs))
    assert short[0].record.windows == 50 and short[0].record.desired
    with pytest.raises(BadInput, match="no /tdoa/peaks"):
        list(run_stage(InitClusterStage(InitClusterConfig()), []))


def test_two_sources_listen_multi_windows_with_the_coactivity_selection() -> None:
    peaks, _ = reverberant_pair(60, 4)
    msgs = [Message("/tdoa/peaks", p.stamp, p) for p in peaks]
    cases = [  # (config, windows clustered): N still, and the turn's windows after them (two sources)
        (InitClusterConfig(sources=2, windows=20, multi_windows=50, turn=0.0), 50),
        (InitClusterConfig(sources=2, windows=20, multi_windows=None, turn=0.0), 20),
        (InitClusterConfig(sources=2, windows=20, multi_windows=50, selection="best", turn=0.0), 20),  # type: ignore[arg-type]
        (InitClusterConfig(sources=1, windows=20, multi_windows=50), 20),
        (InitClusterConfig(sources=2, windows=20, multi_windows=50, turn_windows=10), 60),
        (InitClusterConfig(sources=2, windows=20, multi_windows=None, turn_windows=30), 50),
    ]
    for config, n in cases:
        assert config.window_count == n
        (out,) = run_stage(InitClusterStage(config), msgs)
        assert out.record.windows == n and out.log_time == peaks[n - 1].stamp


@settings(max_examples=40, deadline=None)
@given(
    n=st.integers(5, 30),
    centres=st.lists(st.integers(-12, 12), min_size=1, max_size=4, unique=True),
    seed=st.integers(0, 2**31),
)
def test_well_separated_clusters_match_brute_force_counts(n: int, centres: list[int], seed: int) -> None:
    """Sources >= 3 samples apart, jitter < 0.3 samples, threshold 1 sample: each cluster's frequency
    and mean rank must equal the directly counted presence and rank of its source."""
    rng = np.random.default_rng(seed)
    truth = sorted(3 * c * SAMPLE for c in set(centres) if abs(3 * c * SAMPLE) < A)
    present = rng.random((n, len(truth))) < 0.7
    windows, ranks = [], {t: [] for t in truth}
    for i in range(n):
        here = [t for t, p in zip(truth, present[i], strict=True) if p]
        order = rng.permutation(len(here))
        tdoa = [here[j] + rng.uniform(-0.3, 0.3) * SAMPLE for j in order]
        for r, j in enumerate(order):
            ranks[here[j]].append(r)
        windows.append(_window(i, tdoa))
    clusters = {round(c.tdoa / SAMPLE / 3): c for c in cluster_peaks(windows, InitClusterConfig(zero="keep"))}
    for t in truth:
        if not ranks[t]:
            continue
        c = clusters[round(t / SAMPLE / 3)]
        assert c.frequency == pytest.approx(len(ranks[t]) / n)
        assert c.mean_rank == pytest.approx(np.mean(ranks[t]))
        assert abs(c.tdoa - t) < 0.3 * SAMPLE
    assert len(clusters) == sum(1 for t in truth if ranks[t])


# --- real recordings: Multi_SSL, two loudspeakers (MIT licence, data/multi_ssl/LICENSE) ---------------

MIC = 0.02285 * np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]])  # ch0..ch3 (x, y) in m, README


def far_field_tdoa(left: int, right: int, azimuth_deg: float, elevation_deg: float) -> float:
    """t_right - t_left (s) of a far source at the given azimuth/elevation, c = 343 m/s."""
    az, el = np.radians(azimuth_deg), np.radians(elevation_deg)
    u = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az)])
    return float(-(MIC[right] - MIC[left]) @ u / 343.0)


def peaks_of_recording(path: Path, left: int, right: int, front_end: str, window: int = 1024) -> list:
    """TDOA peaks of a channel pair. Windows more than 5 dB below the file's median energy are gated
    (empty), as silent frames only add spurious peaks (data README).

    front_end "plain": the reference GCC-PHAT below; "tdoa": the product's stage, its paper defaults
    except the pair's distance, a x16 grid (the aperture is only 3 samples) and a search margin of a
    quarter sample (a margin of one sample piles clipped peaks at +-A on so short a pair).
    """
    x, rate = sf.read(path, dtype="float64")
    pair = np.ascontiguousarray(x[:, [left, right]])
    d = float(np.linalg.norm(MIC[right] - MIC[left]))
    if front_end == "tdoa":
        cfg = TdoaConfig(d=d, pooling="max", padding=16, lag_margin=0.25 / RATE, gate_floor_db=5.0)
        return tdoa_of_signal(pair, int(rate), cfg)
    energy = [np.mean(pair[s : s + window] ** 2) for s in range(0, len(pair) - window + 1, window)]
    gate = 10 ** (-0.5) * float(np.median(energy))
    return gcc_phat_windows(pair, rate, d / 343.0, window=window, min_energy=gate)


def gcc_phat_windows(
    x: np.ndarray,
    rate: float,
    a: float,
    *,
    window: int = 1024,
    p: int = 5,
    interp: int = 16,
    min_energy: float = 1e-6,
) -> list[TdoaPeaks]:
    """A plain whole-window GCC-PHAT (no pooling), p best local maxima within [-A, A], x`interp` grid.

    Independent of soundservo.stages.tdoa on purpose: it is the reference the tests measure against.
    Windows below `min_energy` (mean square) are gated: they give a window without peaks.
    """
    out = []
    m = int(np.floor(a * rate * interp))
    lags = np.arange(-m - 1, m + 2)
    for s in range(0, x.shape[0] - window + 1, window):
        w = x[s : s + window]
        stamp = round((s + window) * 1e9 / rate)
        energy = float(np.mean(w**2))
        if energy < min_energy:
            out.append(TdoaPeaks(stamp, [], [], a, energy))
            continue
        cs = np.fft.rfft(w[:, 1], 2 * window) * np.conj(np.fft.rfft(w[:, 0], 2 * window))
        n = 2 * window * interp
        r = np.fft.irfft(cs / np.maximum(np.abs(cs), 1e-12), n)[lags % n]
        k = np.flatnonzero((r[1:-1] > r[:-2]) & (r[1:-1] >= r[2:])) + 1
        best = k[np.argsort(-r[k], kind="stable")][:p]
        out.append(TdoaPeaks(stamp, lags[best] / (rate * interp), r[best], a, energy))
    return out


TWO_SOURCE = sorted(p for p in DATA.rglob("*.wav") if re.match(r"a\d+e\d+_a\d+e\d+_\d+_", p.name))


@pytest.mark.parametrize("front_end", ["plain", "tdoa"])
@pytest.mark.parametrize("path", TWO_SOURCE, ids=lambda p: p.name)
def test_multi_ssl_two_sources_found_for_a_channel_pair(path: Path, front_end: str) -> None:
    """Sources at (az 180, el 20) and (az 225, el 35); pair (ch1 left, ch3 right), 64.6 mm apart, gives
    +125.2 us and 0.0 us (far field): the second source sits on the pair's axis normal, so the tau = 0
    zone must be kept (zero="keep"). Bound: 0.5 sample at 16 kHz = 31 us, which covers the loudspeaker
    placement (+-2 deg moves tau by +-6 us), the far-field error at 0.5 m (< 1 us for a 6.5 cm array)
    and the frame-level jitter of a 1024-sample GCC-PHAT (README: medians of 20-60 us; the cluster mean
    over ~30 members divides it by ~5). Measured on the three files: worst 12 us (plain), 16 us (tdoa)."""
    truth = sorted([far_field_tdoa(1, 3, 180, 20), far_field_tdoa(1, 3, 225, 35)])
    assert truth == pytest.approx([0.0, 125.2e-6], abs=0.1e-6)
    peaks = peaks_of_recording(path, 1, 3, front_end)
    # The aperture is only 3 samples, so random peaks fill a +-0.5 sample bin often (chance level
    # 1 - (5/6)^3 = 0.42 of the non-gated windows, ~0.3 of all): ranking, not the floor, decides here.
    config = InitClusterConfig(sources=2, windows=len(peaks), threshold=0.5, min_frequency=0.2, zero="keep")
    init = init_cluster(peaks, config)
    np.testing.assert_allclose(init.tdoa, truth, atol=0.5 * SAMPLE)
    # The default policy never takes the source at tau = 0 (it raises, or takes a weaker cluster).
    default = InitClusterConfig(sources=2, windows=len(peaks), threshold=0.5, min_frequency=0.2)
    assert [c.artefact for c in cluster_peaks(peaks, default) if abs(c.tdoa) < 0.25 * SAMPLE] == [True]


def test_multi_ssl_files_are_present() -> None:
    assert len(TWO_SOURCE) >= 2 and (DATA / "LICENSE").exists()


def drowned_voice(n: int, seed: int) -> tuple[list[TdoaPeaks], dict[str, float]]:
    """reverberant_pair's S1 and its reflection, and a voice at -11 samples that is in no window's peaks
    (drowned by the broadband S1, as a talker next to the noise bursts)."""
    peaks, where = reverberant_pair(n, seed)
    keep = [TdoaPeaks(p.stamp, p.tdoa[np.abs(p.tdoa - where["s2"]) > 0.5 * SAMPLE],
                      p.score[np.abs(p.tdoa - where["s2"]) > 0.5 * SAMPLE], p.a, p.energy) for p in peaks]  # fmt: skip
    return keep, {**where, "voice": -11 * SAMPLE}


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_voiced_anchor_is_one_source_and_the_coactivity_rule_gives_the_other(seed: int) -> None:
    """Without the anchor the voice cannot be found (it is in no peak: S1 + its reflection are taken);
    with it, the anchor and S1, not S1's reflection (co-active with S1, less direct), nor the anchor's
    own clusters (none within 2 x threshold)."""
    peaks, where = drowned_voice(150, seed)
    config = InitClusterConfig(sources=2)
    alone = init_cluster(peaks, config).tdoa
    assert not np.any(np.abs(alone - where["voice"]) <= 2 * SAMPLE)
    init = init_cluster(peaks, config, anchor=where["voice"])
    np.testing.assert_allclose(init.tdoa, sorted([where["voice"], where["s1"]]), atol=0.3 * SAMPLE)
    assert init.tdoa[0] == where["voice"]  # the anchor's own value, not a cluster's
    # its frequency is that of the peaks within the threshold of it (only random ones here), counted
    near = [np.any(np.abs(p.tdoa - where["voice"]) <= SAMPLE) for p in peaks]
    assert init.frequency[0] == pytest.approx(np.mean(near)) and init.frequency[0] < 0.3 and init.frequency[1] > 0.8
    # no anchor, a NaN anchor (no voice heard) and anchor "none" are the peaks-alone rule
    np.testing.assert_array_equal(init_cluster(peaks, config, anchor=float("nan")).tdoa, alone)


def test_an_anchor_without_other_candidates_falls_back_to_the_clusters() -> None:
    """Every eligible cluster within 2 x threshold of the anchor: the rules without it apply (and here
    refuse: one consistent cluster for two sources)."""
    config = InitClusterConfig(sources=2)
    one = still_scene(150, [3.0 * SAMPLE], seed=5, zero_artefact=False)
    with pytest.raises(BadInput, match="consistent"):
        init_cluster(one, config, anchor=3.5 * SAMPLE)


def test_the_stage_anchors_on_the_voice_it_hears_in_the_audio() -> None:
    """End to end on a synthetic scene (tests/stages/test_harmonic.py): a voice at +6 samples and a
    white noise 3 dB louder at -9, both pure delays; the stage reads /audio and /tdoa/peaks in log
    order, anchors on the voice and finds the noise among the clusters. Anchor "none", or one source
    without the onset cue: the peaks alone (the stage does not subscribe to /audio then); one source
    with it: the onsets only."""
    from test_harmonic import scene

    from soundservo.log.records import Audio

    x = scene(seconds=8.5)
    peaks = tdoa_of_signal(x / 32768.0, int(RATE), TdoaConfig())
    audio = [Audio(round(i * 1e9 / RATE), int(RATE), x[i : i + 256]) for i in range(0, x.shape[0], 256)]
    msgs = sorted([Message("/audio", a.stamp, a) for a in audio] + [Message("/tdoa/peaks", p.stamp, p) for p in peaks],
                  key=lambda m: m.log_time)  # fmt: skip
    stage = InitClusterStage(InitClusterConfig(sources=2))
    assert stage.topics == {"/audio", "/tdoa/peaks", "/odom"}  # /odom: the turn after the still windows
    (out,) = run_stage(stage, msgs)
    assert stage.listener.anchor is not None and stage.listener.anchor.found
    np.testing.assert_allclose(out.record.tdoa, [-9.0 * SAMPLE, 6.0 * SAMPLE], atol=0.5 * SAMPLE)
    assert 6.0 * SAMPLE - 0.5 * SAMPLE < stage.listener.anchor.tdoa < 6.0 * SAMPLE + 0.5 * SAMPLE
    # the voice is heard in the first step's still windows: it stops at the N-th window (8.5 s of audio:
    # the stage emits at the end of input, 9 windows into the turn's 150)
    assert stage.listener.evidence.frames <= (peaks[149].stamp * RATE / 1e9) / 256
    assert out.record.windows == len(peaks) > 150
    peaks_alone = (InitClusterConfig(sources=1, onset_weight=0.0), InitClusterConfig(sources=2, selection="coactivity"))  # type: ignore[arg-type]
    for config in peaks_alone:
        plain = InitClusterStage(config)
        assert plain.topics - {"/odom"} == {"/tdoa/peaks"}
        assert len(list(run_stage(plain, msgs))) == 1
        assert plain.listener.anchor is None and plain.listener.onsets is None
    # one source with the onset cue (the default) reads /audio for the onsets only, never for a voice
    one = InitClusterStage(InitClusterConfig(sources=1))
    assert one.topics == {"/audio", "/tdoa/peaks"}
    (init,) = run_stage(one, msgs)
    assert init.record.tdoa.size == 1  # one of the two pure delays
    assert np.min(np.abs(init.record.tdoa[0] - np.array([-9.0, 6.0]) * SAMPLE)) <= 0.5 * SAMPLE
    assert one.listener.onsets is not None and one.listener.onsets.weight > 0
    assert one.listener.evidence is None and one.listener.anchor is None
    with pytest.raises(BadInput, match="selection"):
        InitClusterConfig(selection="pitch")  # type: ignore[arg-type]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_anchored_choice_weighs_the_energy_cue(seed: int) -> None:
    """loud_and_steady with its loud S1 as the anchor (the voice drives the energy): without the cue
    the other is R (more direct-looking, not co-active with S1); with it (the default with an anchor,
    whatever `energy_contrast`) S2, whose peaks give way when S1 is loud."""
    peaks, where = loud_and_steady(150, seed)
    wrong, right = sorted([where["s1"], where["reflection"]]), sorted([where["s1"], where["s2"]])
    off = InitClusterConfig(sources=2, anchored_energy_contrast=0.0)
    np.testing.assert_allclose(init_cluster(peaks, off, anchor=where["s1"]).tdoa, wrong, atol=0.3 * SAMPLE)
    on = InitClusterConfig(sources=2)
    assert on.anchored_energy_contrast == 1.0 and on.energy_contrast == 0.0
    np.testing.assert_allclose(init_cluster(peaks, on, anchor=where["s1"]).tdoa, right, atol=0.3 * SAMPLE)
    with pytest.raises(BadInput, match="anchored_energy_contrast"):
        InitClusterConfig(anchored_energy_contrast=-1.0)


@pytest.mark.parametrize("seed", [0, 1, 3])  # seed 2: the random peaks near the anchor happen to favour S2
def test_over_a_turn_the_anchors_evidence_is_read_at_its_own_cluster(seed: int) -> None:
    """loud_and_steady with the anchor 1.3 samples off S1's cluster (a harmonic curve's maximum beside
    its source's peaks): read at the anchor's TDOA its evidence series holds only random peaks (no
    co-activity, no energy cue: R, the more direct-looking, is taken); read at S1's cluster, the nearest
    within turned_anchor_reach x threshold, it is S1's, and the choice is S2, as with the anchor on S1.
    Over a turn (every window taken back from a 1e-6 rad turn) it is read at the cluster, the output
    keeping the anchor's own TDOA; still, or with reach 0, or with no cluster in reach, at the TDOA."""
    peaks, where = loud_and_steady(150, seed)
    off, s2, r = where["s1"] + 1.3 * SAMPLE, where["s2"], where["reflection"]
    config = InitClusterConfig(sources=2)
    at_anchor = best_set(peaks, np.r_[off, s2, r], 2, 1, config.anchored_energy_contrast, config.threshold_s)
    at_cluster = best_set(peaks, np.r_[where["s1"], s2, r], 2, 1, config.anchored_energy_contrast, config.threshold_s)
    assert at_anchor == [0, 2] and at_cluster == [0, 1]  # the trap: where the series is read decides
    windows = [turned(p, 1e-6) for p in peaks]
    init = init_cluster(windows, config, anchor=off)
    np.testing.assert_allclose(init.tdoa, sorted([off, s2]), atol=0.3 * SAMPLE)
    assert off in init.tdoa  # the anchor's own value, not its cluster's
    np.testing.assert_allclose(init_cluster(peaks, config, anchor=off).tdoa, sorted([off, r]), atol=0.3 * SAMPLE)
    no_reach = InitClusterConfig(sources=2, turned_anchor_reach=0.0)
    np.testing.assert_allclose(init_cluster(windows, no_reach, anchor=off).tdoa, sorted([off, r]), atol=0.3 * SAMPLE)
    short = InitClusterConfig(sources=2, turned_anchor_reach=1.0)  # S1's cluster is 1.3 thresholds away
    np.testing.assert_allclose(init_cluster(windows, short, anchor=off).tdoa, sorted([off, r]), atol=0.3 * SAMPLE)
    for bad in (-1.0, float("nan"), float("inf")):
        with pytest.raises(BadInput, match="turned_anchor_reach"):
            InitClusterConfig(turned_anchor_reach=bad)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_anchored_choice_weighs_the_onset_cue(seed: int) -> None:
    """drowned_voice with the voice as the anchor: the co-activity rule takes S1 (more direct than its
    reflection, which the peaks cannot tell from S1 otherwise). An onset correlation is a factor
    (onset ** anchored_onset_weight) on each candidate's directness: one that hears the reflection
    500 times as strongly at the onsets turns the choice at weight 1 (0.6 / 0.45 directness is only
    1.3 times), not at weight 0; a flat one changes nothing; None is the rule without it."""
    peaks, where = drowned_voice(150, seed)
    voice, s1, echo = where["voice"], where["s1"], where["reflection"]

    def onsets(taus: np.ndarray) -> np.ndarray:
        return np.where(np.abs(taus - echo) < 0.5 * SAMPLE, 0.5, 0.001)

    default = InitClusterConfig(sources=2)
    assert default.anchored_onset_weight == 0.25 and default.turned_onset_weight == 0.75
    for config, used, expected in [
        (default, None, s1),
        (default, lambda taus: np.full(taus.shape, 0.3), s1),
        (InitClusterConfig(sources=2, anchored_onset_weight=0.0), onsets, s1),
        (InitClusterConfig(sources=2, anchored_onset_weight=1.0), onsets, echo),
    ]:
        init = init_cluster(peaks, config, anchor=voice, onsets=used)
        np.testing.assert_allclose(init.tdoa, sorted([voice, expected]), atol=0.3 * SAMPLE)
    with pytest.raises(BadInput, match="anchored_onset_weight"):
        InitClusterConfig(anchored_onset_weight=-0.5)


def test_a_turned_first_step_weighs_the_onset_cue_with_its_own_power() -> None:
    """The same scene heard over a turn (every window taken back from a 1e-6 rad turn: the same TDOAs,
    each peak under both hypotheses): the onset power is `turned_onset_weight`, not the still step's."""
    peaks, where = drowned_voice(150, 0)
    voice, s1, echo = where["voice"], where["s1"], where["reflection"]
    windows = [turned(p, 1e-6) for p in peaks]

    def onsets(taus: np.ndarray) -> np.ndarray:
        return np.where(np.abs(taus - echo) < 0.5 * SAMPLE, 0.5, 0.001)

    for still_power, turned_power, expected in [(1.0, 0.0, s1), (0.0, 1.0, echo)]:
        config = InitClusterConfig(sources=2, anchored_onset_weight=still_power, turned_onset_weight=turned_power)
        init = init_cluster(windows, config, anchor=voice, onsets=onsets)
        np.testing.assert_allclose(init.tdoa, sorted([voice, expected]), atol=0.3 * SAMPLE)
    for bad in ({"turned_onset_weight": -1.0}, {"straight_onset": -0.1}, {"straight_onset": float("nan")}):
        with pytest.raises(BadInput, match=next(iter(bad))):
            InitClusterConfig(**bad)


def test_one_source_weighs_the_onset_cue() -> None:
    """One source: the best-scored cluster (the paper), unless the onset correlation says otherwise:
    the score times onset ** onset_weight, over the `candidates` best clusters. Two still sources, S1
    at -6 and S2 at +2 (reverberant_pair: S1's cluster scores 2.2 times S2's); an onset cue 100 times
    stronger at S2 takes S2 at weight 1, not at weight 0 or without the cue; a flat one keeps S1. A cue
    only twice as strong takes S2 at the default power 2 (2 ** 2 > 2.2), not at 0.5 or 1."""
    peaks, where = reverberant_pair(60, 0)
    s1, s2 = where["s1"], where["s2"]

    def onsets(taus: np.ndarray) -> np.ndarray:
        return np.where(np.abs(taus - s2) < 0.5 * SAMPLE, 0.3, 0.003)

    def twice(taus: np.ndarray) -> np.ndarray:
        return np.where(np.abs(taus - s2) < 0.5 * SAMPLE, 0.06, 0.03)

    default = InitClusterConfig(sources=1)
    assert default.onset_weight == 2.0 and default.listens
    for config, used, expected in [
        (default, None, s1),
        (default, lambda taus: np.full(taus.shape, 0.2), s1),
        (InitClusterConfig(sources=1, onset_weight=0.0), onsets, s1),
        (InitClusterConfig(sources=1, onset_weight=1.0), onsets, s2),
        (default, twice, s2),
        (InitClusterConfig(sources=1, onset_weight=1.0), twice, s1),
        (InitClusterConfig(sources=1, onset_weight=0.5), twice, s1),
    ]:
        init = init_cluster(peaks, config, onsets=used)
        np.testing.assert_allclose(init.tdoa, [expected], atol=0.3 * SAMPLE)
    assert not InitClusterConfig(sources=1, onset_weight=0.0).listens
    with pytest.raises(BadInput, match="onset_weight"):
        InitClusterConfig(onset_weight=float("nan"))


@pytest.mark.parametrize("sources", [1, 2])
def test_the_listener_refuses_bad_audio(sources: int) -> None:
    """What the first step hears (one source: the onsets; two: the voice too): a wrong channel count and
    a rate that changes mid-stream are refused with a message (an /audio record is int16, so it cannot
    hold NaN; the evidences refuse NaN from their own callers, tests/stages/test_onsets.py)."""
    from soundservo.log.records import Audio

    with pytest.raises(BadInput, match="2 channels"):
        VoiceListener(InitClusterConfig(sources=sources)).listen(Audio(0, 48000, np.zeros((480, 3), np.int16)))
    ok = VoiceListener(InitClusterConfig(sources=sources))
    ok.listen(Audio(0, 48000, np.zeros((480, 2), np.int16)))
    with pytest.raises(BadInput, match="sample rate"):
        ok.listen(Audio(10_000_000, 16000, np.zeros((160, 2), np.int16)))
