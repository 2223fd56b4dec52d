"""Processors of the `linear_test` policy (tests only): LeRobot's default pipelines, no statistics."""

from lerobot.processor.factory import make_default_pre_post_processors


def make_linear_test_pre_post_processors(config, dataset_stats=None, **kwargs):
    return make_default_pre_post_processors(config, dataset_stats)
