"""Sensor models: the Arduino force firmware (appendix A.1) and the UWB fix model, each seeded
and checked against what they must produce."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim.firmware import CAL_OFFSET_N, FirmwareOutput, FirmwareParams, PlateFirmware, counts_for_force, force_for_average
from sim.physics import BodyPose
from sim.uwb_model import TagMount, UwbModel, UwbParams


def run_firmware(params: FirmwareParams, force_n, seconds: float = 20.0, seed: int = 1, start_s: float = 0.0):
    fw = PlateFirmware(params, np.random.default_rng(seed), start_s=start_s)
    hist_t, hist_f = np.asarray(force_n[0], float), np.asarray(force_n[1], float)
    outs = []
    t = start_s
    while t < start_s + seconds:
        t += 0.1
        outs += fw.run_until(t, hist_t, hist_f)
    return outs


def test_calibration_curve_round_trips():
    for f in (-182.48, 0.0, 27.5, 850.0):
        assert force_for_average(counts_for_force(f) / 10.0) == pytest.approx(f)
    assert counts_for_force(-CAL_OFFSET_N) == pytest.approx(0.0)


def test_constant_force_is_reported_every_500_ms_within_a_newton():
    outs = run_firmware(FirmwareParams(), ([0.0], [27.0]))
    assert 37 <= len(outs) <= 40  # 500 ms plus the loop's blocking, over 20 s
    gaps = np.diff([o.t_s for o in outs])
    assert gaps.min() >= 0.5 and gaps.max() <= 0.56
    forces = np.array([o.force_n for o in outs[1:]])
    assert np.abs(forces - 27.0).max() < 1.0
    assert np.std(forces) < 0.3  # ~1,700 samples averaged per output


def test_offset_error_shifts_every_reading():
    outs = run_firmware(FirmwareParams(offset_n=8.0), ([0.0], [27.0]))
    forces = np.array([o.force_n for o in outs[1:]])
    assert np.mean(forces) == pytest.approx(35.0, abs=0.5)


def test_glitches_are_rejected_by_the_3_sigma_rule():
    # 0.2 % of the samples read 0 or 1023 counts: outside 3 σ of the block, so rejected
    outs = run_firmware(FirmwareParams(glitch_prob=0.002), ([0.0], [27.0]))
    forces = np.array([o.force_n for o in outs[1:]])
    assert np.abs(forces[forces > -100] - 27.0).max() < 1.0


def test_many_glitches_widen_the_window_and_bias_the_average_as_the_original_does():
    # the firmware's σ includes the glitches, so at 2 % the window grows past the 0-count
    # glitches and they pull the average down: kept, because the real plates did this
    outs = run_firmware(FirmwareParams(glitch_prob=0.02), ([0.0], [27.0]))
    forces = np.array([o.force_n for o in outs[1:]])
    assert 22.0 < np.median(forces) < 26.5


def test_a_step_shows_up_within_one_or_two_outputs():
    outs = run_firmware(FirmwareParams(), ([0.0, 5.0], [10.0, 60.0]), seconds=10.0)
    after = [o for o in outs if o.t_s > 5.0]
    assert after[1].force_n == pytest.approx(60.0, abs=1.0)
    assert all(o.force_n == pytest.approx(10.0, abs=1.0) for o in outs[1:] if o.t_s < 5.0)


def test_same_seed_same_lines_other_seed_other_noise():
    a = [o.force_n for o in run_firmware(FirmwareParams(), ([0.0], [27.0]), seconds=5, seed=3)]
    b = [o.force_n for o in run_firmware(FirmwareParams(), ([0.0], [27.0]), seconds=5, seed=3)]
    c = [o.force_n for o in run_firmware(FirmwareParams(), ([0.0], [27.0]), seconds=5, seed=4)]
    assert a == b and a != c


def test_full_scale_saturates_at_1023_counts():
    outs = run_firmware(FirmwareParams(), ([0.0], [5000.0]), seconds=3)
    assert outs[-1].force_n == pytest.approx(force_for_average(102.3), abs=0.5)


class ChunkedFirmware(PlateFirmware):
    """The firmware loop as first written: a read per stretch of iterations, the averages as
    the Arduino code spells them. `run_until` plans a span and reads it at once; the two must
    print the same lines at the same times."""

    def _cal_average(self) -> None:
        mem = self.mem[:250]
        total = float(np.floor(mem).sum())
        m = self.m
        average = (self.tot_average * m + total) / (m + 250)
        var = float(np.mean((mem - average) ** 2))
        k = self.k
        self.tot_var = math.nan if k == 0 else self.tot_var * ((k - 250.0) / k) + 250 * var / k
        dev = math.sqrt(self.tot_var) if self.tot_var >= 0 else math.nan
        if math.isnan(dev):
            return
        ok = (mem >= average - self.p.rule * dev) & (mem <= average + self.p.rule * dev)
        if ok.sum():
            self.tot_average = (self.tot_average * m + float(mem[ok].sum())) / (m + int(ok.sum()))
            self.m = m + int(ok.sum())

    def run_until(self, t_end, hist_t, hist_f):
        out, p = [], self.p
        while self.t < t_end:
            if self.n >= 250:
                self.n = -1
                self._cal_average()
                self.t += p.calaverage_s
                continue
            count = min(250 - self.n, max(1, int(math.ceil((t_end - self.t) / p.sample_s))))
            t_read = self.t + p.sample_s * np.arange(count)
            t_check = t_read + p.sample_s
            fire = np.flatnonzero(np.floor(t_check * 1000.0) >= self.previous_ms + p.output_ms)
            if fire.size:
                count = int(fire[0]) + 1
                t_read, t_check = t_read[:count], t_check[:count]
            self.mem[self.n + 1 : self.n + 1 + count] = self._read(t_read, hist_t, hist_f)
            self.n += count
            self.k += count
            self.t = float(t_check[-1])
            if fire.size:
                self.previous_ms = math.floor(self.t * 1000.0)
                out.append(FirmwareOutput(self.t, self._output()))
                self.t += p.calaverage_s
        return out


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_the_planned_loop_prints_what_the_iteration_by_iteration_loop_prints(seed):
    rng = np.random.default_rng(seed)
    hist_t = np.arange(0.0, 31.0, 1 / 120)
    hist_f = 30 + 20 * np.sin(hist_t) + rng.normal(0, 3, hist_t.size)
    params = FirmwareParams(glitch_prob=0.01, offset_n=1.5)
    start = float(rng.uniform(0, 0.5))
    planned = PlateFirmware(params, np.random.default_rng(seed + 10), start_s=start)
    chunked = ChunkedFirmware(params, np.random.default_rng(seed + 10), start_s=start)
    a, b = [], []
    t = 0.0
    while t < 30.0:  # calls at ragged times: every step, now and then a long stretch
        t += 1 / 240 if rng.random() < 0.9 else float(rng.uniform(0.05, 1.5))
        a += planned.run_until(t, hist_t, hist_f)
        b += chunked.run_until(t, hist_t, hist_f)
        assert (planned.t, planned.n, planned.k, planned.previous_ms) == (chunked.t, chunked.n, chunked.k, chunked.previous_ms)
    assert len(a) == len(b) > 50
    assert [o.t_s for o in a] == [o.t_s for o in b]
    assert np.abs(np.array([o.force_n for o in a]) - [o.force_n for o in b]).max() < 1e-9


TAGS = [
    TagMount("0000A001", "robot1", 0.0, 0.25),
    TagMount("0000A002", "robot1", 0.0, -0.25),
    TagMount("0000F001", None, x_m=6.0, y_m=9.0),
]


def pose_of(body: str) -> BodyPose:
    return BodyPose(1.0, -5.0, math.pi / 2)


def test_uwb_rate_noise_outliers_and_dropouts_match_their_parameters():
    params = UwbParams(burst_rate_hz=0.0)
    model = UwbModel(params, TAGS, np.random.default_rng(7))
    fixes = model.fixes_until(600.0, pose_of)
    per_tag = {m.tag: [f for f in fixes if f.tag == m.tag] for m in TAGS}
    for tag, fs in per_tag.items():
        assert len(fs) == pytest.approx(600 * 12 * 0.98, rel=0.02)
    # robot heading +y: its left tag (0, +0.25) sits at x = 1 − 0.25
    left = per_tag["0000A001"]
    good = np.array([(f.x_m, f.y_m) for f in left if not f.outlier])
    assert np.mean(good, axis=0) == pytest.approx([0.75, -5.0], abs=0.01)
    assert np.std(good, axis=0) == pytest.approx([0.15, 0.15], rel=0.05)
    outliers = [f for f in fixes if f.outlier]
    assert len(outliers) / len(fixes) == pytest.approx(0.02, rel=0.2)
    ref = np.array([(f.x_m, f.y_m) for f in per_tag["0000F001"] if not f.outlier])
    assert np.mean(ref, axis=0) == pytest.approx([6.0, 9.0], abs=0.01)
    assert all(f.t_out_s - f.t_blink_s == pytest.approx(0.05) for f in fixes)
    times = [f.t_blink_s for f in fixes]
    assert times == sorted(times)


def test_uwb_bursts_darken_a_tag_for_about_the_burst_length():
    params = UwbParams(dropout_prob=0.0, outlier_prob=0.0, burst_rate_hz=0.2, burst_mean_s=1.0)
    model = UwbModel(params, TAGS[:1], np.random.default_rng(2))
    fixes = model.fixes_until(300.0, pose_of)
    gaps = np.diff([f.t_blink_s for f in fixes])
    assert gaps.max() > 1.0  # some bursts longer than a second
    lost_fraction = 1 - len(fixes) / model.blinks
    assert lost_fraction == pytest.approx(0.2 * 1.0, abs=0.08)  # dark ≈ rate × mean length


def test_uwb_is_deterministic_for_a_seed():
    a = UwbModel(UwbParams(), TAGS, np.random.default_rng(5)).fixes_until(10.0, pose_of)
    b = UwbModel(UwbParams(), TAGS, np.random.default_rng(5)).fixes_until(10.0, pose_of)
    assert a == b


def test_bad_uwb_parameters_are_refused_by_name():
    with pytest.raises(ValueError, match="outlier_prob"):
        UwbParams(outlier_prob=1.5)
    with pytest.raises(ValueError, match="duplicate"):
        UwbModel(UwbParams(), TAGS + TAGS[:1], np.random.default_rng(0))


def test_uwb_bias_wanders_slowly_with_its_sigma():
    params = UwbParams(sigma_m=0.0, outlier_prob=0.0, dropout_prob=0.0, burst_rate_hz=0.0, bias_sigma_m=0.05, bias_tau_s=5.0)
    model = UwbModel(params, TAGS[2:], np.random.default_rng(11))
    fixes = model.fixes_until(2000.0, pose_of)
    err = np.array([f.x_m - 6.0 for f in fixes])
    assert np.std(err) == pytest.approx(0.05, rel=0.15)
    lag1 = np.corrcoef(err[:-1], err[1:])[0, 1]
    assert lag1 == pytest.approx(math.exp(-1 / 12 / 5.0), abs=0.01)  # correlated fix to fix
    # ... unlike the white noise, which an average of many fixes removes
    assert abs(np.mean(err[:120])) > 0.005 or abs(np.mean(err[120:240])) > 0.005
