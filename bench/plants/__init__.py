"""Plants by the lowercase name used in configs, CSV files and plot legends."""

from bench.plants.base import FeedbackLinearizable, Plant
from bench.plants.flexjoint import FlexJoint, FlexJointParams
from bench.plants.twolink import TwoLink, TwoLinkParams

PLANTS: dict[str, type] = {
    "flexjoint": FlexJoint,
    "twolink": TwoLink,
}

__all__ = ["PLANTS", "FeedbackLinearizable", "FlexJoint", "FlexJointParams", "Plant", "TwoLink",
           "TwoLinkParams"]
