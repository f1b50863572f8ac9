"""compare_irm: every IRM variant trained and evaluated alike (`python experiments/compare_irm.py`).

    python experiments/compare_irm.py --workdir runs/compare_irm

The `tiny` DRN (0.74 M parameters) at 64x96 on DIS triangulations of embedded frames 0-139,
evaluated on the held-out frames 150-199, 1,000 steps; every variant at K = 3, `surrogate`
and `grad` also at K = 1 and 5; 2 seeds each; the same steps, batch, schedule and relative-error Laplace loss
for all. Sized (resolution, width, steps) so that the whole comparison fits about 2 hours on
this project's 2-core CPU; the measured time and results are in docs/irm_comparison.md.
"""

from ml_collections import config_dict

from experiments.configs import default


def get_config() -> config_dict.ConfigDict:
    c = default.get_config()
    c.data.train_crop = ()  # whole keyframes, as its numbers were measured
    # The networks themselves are compared: no photometric augmentation, no triangulation gate,
    # sigma the network's alone, metric inputs (as its numbers were measured).
    c.data.photometric_augment = False
    c.model.update(keep_triangulation=0.0, triangulation_sigma=0.0, depth_scale="none")
    c.name = "compare_irm"
    c.data.size = (64, 96)
    c.model.width = "tiny"
    c.model.iterations = 3
    c.optim.steps = 1000
    c.optim.learning_rate = 1e-3
    c.optim.warmup_steps = 50
    c.loop.checkpoint_every = 250
    c.loop.progress = False
    c.figures = False
    c.compare = config_dict.ConfigDict(dict(
        variants=("surrogate", "grad", "grad_fo", "solver", "solver_implicit", "none"),
        ks=(3,),
        extra_ks={"surrogate": (1, 5), "grad": (1, 5)},
        seeds=(0, 1),
        timing_ks=(1, 3, 5),  # every variant at K = 3; surrogate and grad at all of these
        remat=(False, True),
        timing_repeats=3,
        gradient_batches=4,
        checkpoint_curve=True,  # held-out RMSE at every kept checkpoint: had it stopped moving?
    ))
    return c
