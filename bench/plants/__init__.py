"""Plants by the lowercase name used in configs, CSV files and plot legends."""

from bench.plants.base import FeedbackLinearizable, Plant
from bench.plants.flexjoint import FlexJoint, FlexJointParams

PLANTS: dict[str, type] = {
    "flexjoint": FlexJoint,
}

__all__ = ["PLANTS", "FeedbackLinearizable", "FlexJoint", "FlexJointParams", "Plant"]
