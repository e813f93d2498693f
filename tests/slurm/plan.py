"""The slurm tier's study: 8 videos of 1.25 s at 160×90 (2 segments × 4 conditions, with speech)."""

from tests.support import study_plan

PLAN = study_plan(name="slurm-ci", seed=23)
