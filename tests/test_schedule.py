import pytest

from yolov5_coteach.schedule import forget_rate, num_keep


@pytest.mark.parametrize(
    "epoch, rate, ramp, expected",
    [
        (0, 0.2, 150, 0.0),  # before training
        (1, 0.2, 150, 0.2 / 150),  # epochs count from 1: 0.2 * 1/150
        (75, 0.2, 150, 0.1),  # half-way up the ramp: 0.2 * 75/150
        (150, 0.2, 150, 0.2),  # end of ramp
        (300, 0.2, 150, 0.2),  # min(1, e/T_k) caps at r_hat
        (3, 0.3, 0, 0.3),  # no ramp
    ],
)
def test_forget_rate(epoch, rate, ramp, expected):
    assert forget_rate(epoch, rate, ramp) == pytest.approx(expected)


@pytest.mark.parametrize(
    "n, r, k",
    [
        (10, 0.2, 8),  # ceil(0.8 * 10) = 8 exactly, despite 0.8*10 = 8.000000000000002 in floats
        (10, 0.25, 8),  # ceil(7.5) = 8: the paper rounds up
        (7, 0.2, 6),  # ceil(5.6) = 6
        (3, 0.5, 2),  # ceil(1.5) = 2
        (1, 0.9, 1),  # ceil(0.1) = 1
        (0, 0.2, 0),  # nothing to keep
        (5, 0.0, 5),
    ],
)
def test_num_keep(n, r, k):
    assert num_keep(n, r) == k


def test_bad_schedule_args():
    with pytest.raises(ValueError, match="noise_rate"):
        forget_rate(1, 1.0, 10)
    with pytest.raises(ValueError, match="ramp_epochs"):
        forget_rate(1, 0.2, -1)


def test_estimate_noise_rate_two_modes():
    import numpy as np

    from yolov5_coteach.schedule import estimate_noise_rate

    rng = np.random.default_rng(0)
    # 700 clean boxes with loss ~ e^N(-3, 0.3), 300 noisy with ~ e^N(0, 0.3): the noisy mode holds 30 %
    x = np.exp(np.r_[rng.normal(-3, 0.3, 700), rng.normal(0, 0.3, 300)])
    assert abs(estimate_noise_rate(x) - 0.3) < 0.02
    assert abs(estimate_noise_rate(np.r_[x, [np.nan] * 50]) - 0.3) < 0.02  # NaN (unrankable boxes) ignored
    assert estimate_noise_rate(np.full(100, 0.5)) == 0.0  # one mode: nothing to drop
    assert estimate_noise_rate([0.1, 2.0]) == 0.0  # too few to say


def test_mixture_cap_drops_only_a_separated_high_loss_mode():
    import numpy as np

    from yolov5_coteach.schedule import mixture_cap

    rng = np.random.default_rng(0)
    two = np.r_[rng.lognormal(-4, 0.3, 800), rng.lognormal(0, 0.3, 200)]  # log-modes 4 apart, 20 % high
    assert abs(mixture_cap(two) - 0.2) < 0.02
    assert mixture_cap(rng.lognormal(-2, 0.5, 1000)) == 0.0  # one mode: nothing looks different, drop nothing
    close = np.r_[rng.lognormal(-1, 0.5, 800), rng.lognormal(-0.5, 0.5, 200)]  # modes 1 sd apart: not separated
    assert mixture_cap(close) == 0.0
    assert mixture_cap([0.1, 0.2]) == 0.0 and mixture_cap(np.r_[two, [np.nan, np.inf]]) == mixture_cap(two)
