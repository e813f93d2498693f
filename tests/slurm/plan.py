"""The slurm tier's study: 8 videos of 1.25 s at 160×90 (2 segments × 4 conditions, with speech)."""

from tests.support import FIXTURES, GENEA2020_FBX, ROOT

PLAN = f"""
[study]
name = "slurm-ci"
seed = 23
with_audio = true

[render]
character = "{GENEA2020_FBX}"
resolution = [160, 90]
fps = 20
lead_in_s = 0.25

[[segments]]
audio = "{FIXTURES}/beat_scott/2_scott_0_1_1.wav"
bvh = "{FIXTURES}/beat_scott/2_scott_0_1_1.bvh"
start_s = 12.0
end_s = 13.0

[[segments]]
audio = "{FIXTURES}/beat_scott/2_scott_0_1_1.wav"
bvh = "{FIXTURES}/beat_scott/2_scott_0_1_1.bvh"
start_s = 44.0
end_s = 45.0

[[conditions]]
name = "N"
kind = "natural"

[[conditions]]
name = "M"
kind = "mismatched"

[[conditions]]
name = "SB"
kind = "model"
model = "{ROOT}/ddcccae_core/models/default"

[[conditions]]
name = "MP"
kind = "mean_pose"

[participants]
count = 2

[attention]
per_participant = 0
"""
