"""raft_cpu: the default run with RAFT trained here instead of DIS, to measure which CPU flow is better.

    python experiments/train.py --config raft_cpu

RAFT-small from random weights: supervised on GT flow of 16 procedural `SyntheticSequence`
scenes, then the paper's l_o on the posed training keyframes (embedded frames 0-139), both at
240x320 and batch 4; then the default's DRN on the triangulations of that RAFT (12 iterations),
evaluated on the held-out frames 150-199 like the default. The evaluation's "triangulated" row
is the RAFT-trained-here triangulation, to set against the default run's DIS row. No pretrained
RAFT exists here; what a few CPU minutes of RAFT training give is the question.

Hardware: this project's 2-core CPU. Measured: flow stage 17 min, DRN 5 min (other jobs sharing
the CPU for the first 12 min); its triangulation is twice as wrong as DIS's (held-out RMSE 1.651
against 0.811): docs/results/raft_and_joint.md.
"""

from ml_collections import config_dict

from experiments.configs import default


def get_config() -> config_dict.ConfigDict:
    c = default.get_config()
    c.data.train_crop = ()  # whole keyframes, as its numbers were measured
    c.name = "raft_cpu"
    c.data.flow = "raft"
    c.flow.enabled = True
    c.flow.variant = "small"
    c.flow.synthetic_steps = 100
    c.flow.real_steps = 60
    c.optim.steps = 300
    return c
