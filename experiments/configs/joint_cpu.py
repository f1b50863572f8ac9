"""joint_cpu: raft_cpu followed by the joint stage, to measure what end-to-end fine-tuning adds.

    python experiments/train.py --config joint_cpu

The raft_cpu run (RAFT-small trained here on synthetic GT flow then l_o, the default's DRN for
300 steps on its triangulations), then RAFT and the DRN fine-tuned together for 60 steps of 2
keyframes (4 views each, 240x320) on the DRN loss plus l_o, gradients reaching RAFT through
the triangulation (`jaxmvd.train.joint`). It evaluates the held-out frames 150-199 twice:
`eval_before_joint.*` (the stages trained separately, as the reference does) and `eval.*`
(after the joint stage).

Hardware: this project's 2-core CPU. Time and what it reaches: docs/results/raft_and_joint.md.
"""

from ml_collections import config_dict

from experiments.configs import raft_cpu


def get_config() -> config_dict.ConfigDict:
    c = raft_cpu.get_config()
    c.name = "joint_cpu"
    c.joint.enabled = True
    c.joint.steps = 60
    c.joint.batch_size = 2
    c.joint.raft_learning_rate = 2e-5
    c.joint.drn_learning_rate = 2e-5
    c.loop.checkpoint_every = 20
    return c
