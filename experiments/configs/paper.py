"""paper: the reference setting (REFERENCE §5), for a GPU; not run here.

    python -c "from jaxmvd.models import raft
    raft.convert_pth_to_orbax('raft-things.pth', 'weights/raft_things', 'large')"
    python experiments/train.py --config paper --workdir runs/paper --config.flow.init=weights/raft_things

240x320; RAFT large fine-tuned with the paper's l_o from imported official weights
(`config.flow.init`; without them RAFT would start from random weights), the DRN trained on
triangulations of the fine-tuned RAFT with flip test-time augmentation, as the reference: the
full reference DRN (39.2 M parameters), surrogate IRM, K = 5 in training and 7 at evaluation,
batch 16, Adam 1e-4 with no schedule, decay or clipping, the Laplace NLL on the absolute error.
The frame ranges are the shared samples' (replace them by ScanNet's training scenes for the
paper's numbers). Hardware: one GPU with ~16 GB for batch 16 (not measured: no GPU here).
"""

from ml_collections import config_dict

from experiments.configs import shared


def get_config() -> config_dict.ConfigDict:
    c = shared.get_config()
    c.name = "paper"
    c.data.flow = "raft_flip"
    # The reference's network as it is: no transfer levers (photometric augmentation, the
    # triangulation gate, the triangulation's error in sigma) and metric inputs.
    c.model.update(irm="surrogate", iterations=5, eval_iterations=7, width="reference",
                   keep_triangulation=0.0, triangulation_sigma=0.0, depth_scale="none")
    c.data.photometric_augment = False
    c.optim.update(steps=50_000, batch_size=16, learning_rate=1e-4, schedule="constant", warmup_steps=0,
                   grad_clip=0.0, loss="laplace", loss_error="absolute")
    c.flow.update(enabled=True, variant="large", synthetic_steps=0, real_steps=20_000, batch_size=16,
                  views=2, learning_rate=1e-4, iters=12, eval_iters=12)
    c.loop.checkpoint_every = 1000
    return c
