import pytest

from dwamlib.motion import MotionConfig


def test_paper_defaults():
    cfg = MotionConfig()
    assert (cfg.history_count, cfg.policy_stride, cfg.compute_size) == (4, 4, (64, 64))
    assert cfg.farneback_kwargs() == dict(
        pyr_scale=0.5, levels=3, winsize=15, iterations=3, poly_n=5, poly_sigma=1.2, flags=0
    )
    assert (cfg.fb_relative_error, cfg.fb_absolute_error) == (0.01, 0.5)
    assert (cfg.min_reliable_fraction, cfg.percentile, cfg.statistics_over) == (0.1, 99.0, "valid")
    assert cfg.history_span == 20


@pytest.mark.parametrize(
    "field,value",
    [
        ("history_count", 0),
        ("policy_stride", -1),
        ("compute_size", (64,)),
        ("compute_size", (4, 4)),
        ("winsize", 14),
        ("poly_n", 6),
        ("pyr_scale", 1.0),
        ("fb_absolute_error", -0.1),
        ("min_reliable_fraction", 1.5),
        ("percentile", 0.0),
        ("statistics_over", "pixels"),
        ("render_scale", 0.0),
        ("history_count", 2.0),
    ],
)
def test_impossible_values_name_the_field(field, value):
    with pytest.raises(ValueError, match=f"MotionConfig.{field}"):
        MotionConfig(**{field: value})


def test_dict_round_trip():
    cfg = MotionConfig(policy_stride=2, statistics_over="field", render_scale=3.0)
    assert MotionConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ValueError, match="unknown fields"):
        MotionConfig.from_dict({"stride": 3})
