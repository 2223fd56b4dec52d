"""The episode classes of benchmarks/failure_modes.py (exact, on hand-made flag sequences)."""

from conftest import load_benchmark

fm = load_benchmark("failure_modes.py")


def _flags(grasped: str, placed: str) -> list[dict[str, bool]]:
    return [{"is_grasped": g == "1", "is_obj_placed": p == "1"} for g, p in zip(grasped, placed, strict=True)]


def test_each_episode_falls_in_the_first_matching_class():
    cases = [
        ([0, 1, 1], _flags("011", "011"), "end success"),
        ([0, 1, 0], _flags("011", "011"), "reached, then lost"),
        ([0, 0, 0], _flags("011", "010"), "placed, never at rest"),
        ([0, 0, 0], _flags("010", "000"), "grasped, never placed"),
        ([0, 0, 0], _flags("000", "000"), "never grasped"),
        ([1, 1, 1], [], "end success"),  # success alone decides; missing flags read as False
    ]
    for success, flags, expected in cases:
        assert fm.classify([bool(s) for s in success], flags) == expected
    assert fm.CLASSES == ("end success", "reached, then lost", "placed, never at rest",
                          "grasped, never placed", "never grasped")
