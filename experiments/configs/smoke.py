"""smoke: a whole run in under 2 minutes, for tests and CI.

    python experiments/train.py --config smoke --workdir runs/smoke

The `tiny` DRN (0.74 M parameters, K = 1) at 64x96 for 8 steps of global batch 4 (so that it
splits over 1, 2 or 4 devices) on embedded frames 0-29, evaluated on frames 40-49. Checkpoints
every 2 steps. It checks that the machinery works; its numbers mean nothing.
Hardware: this project's 2-core CPU; time: under 2 minutes (tests/test_training_run.py runs it).
"""

from ml_collections import config_dict

from experiments.configs import default


def get_config() -> config_dict.ConfigDict:
    c = default.get_config()
    c.data.train_crop = ()  # whole 64x96 keyframes (smaller than the default crop)
    c.name = "smoke"
    c.data.train = "embedded:0:30:3"
    c.data.eval = "embedded:40:50:2"
    c.data.calibrate = "embedded:30:40:2"
    c.data.size = (64, 96)
    c.model.width = "tiny"
    c.model.iterations = 1
    c.optim.steps = 8
    c.optim.warmup_steps = 2
    c.optim.learning_rate = 1e-3
    c.loop.checkpoint_every = 2
    c.baseline_windows = (3, 7)
    c.fast_compile = True  # XLA's optimisations off, RBG PRNG: most of a smoke run is compiling
    return c
