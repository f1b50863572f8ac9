"""scannet: the paper's training (REFERENCE §5) on a ScanNet root, for GPUs; not run here.

    # once per dataset (resumable; N hosts: the same command on each, with JAX_PROCESS_ID and
    # JAX_NUM_PROCESSES set, splits the scenes; or let train.py prepare it on its first run)
    jaxmvd prepare /data/scannet --split train --stride 10 --out /data/cache --config scannet \\
        --flow raft_flip --raft-weights weights/raft_things
    # training: one host
    python experiments/train.py --config scannet --workdir runs/scannet \\
        --config.data.train=dataset:/data/scannet:train:10 --config.data.prepared=/data/cache \\
        --config.data.calibrate=dataset:/data/scannet:val:20 --config.flow.init=weights/raft_things
    # N hosts: the same command on every host, with JAX_COORDINATOR_ADDRESS=host0:1234,
    # JAX_NUM_PROCESSES=N and JAX_PROCESS_ID=0..N-1 (docs/training.md); the global batch of 16
    # is split over all devices of all hosts, each process reading its own share of the cache.
    python experiments/evaluate.py --checkpoint runs/scannet /data/scannet --split test

ScanNet's own tree (`scans/sceneXXXX_XX/` with the SensReader export: color/ depth/ pose/
intrinsic/) and its split lists (`scannetv2_train.txt`, ...) open as they are; use the Robust
Vision Challenge split of the paper by writing its scene names to `splits/train.txt` and
`splits/test.txt`. Every 10th frame is a keyframe (about 2.5 M frames over ~1,500 scenes give
~2.5 x 10^5 keyframes; the paper's count is not known). The flow stage fine-tunes RAFT large from
imported official weights (`config.flow.init`) with l_o; the DRN then trains on triangulations
of the fine-tuned RAFT with flip test-time augmentation: the reference DRN (39.2 M parameters),
surrogate IRM, K = 5 (7 at evaluation), batch 16, Adam 1e-4 without schedule, decay or
clipping, the Laplace NLL on the absolute error, evaluation at 240x320.

Hardware and time, as far as they can be stated without a GPU here: one training step of the
reference DRN at K = 5 and batch 2 takes 4.6-4.8 s on this project's 2 CPU cores (PyTorch 2.9-3.8
s; docs/benchmarks.md); on a GPU a batch-16 step needs about 16 GB of memory (XLA's temporaries
for batch 2 on CPU, times 8; not measured on a GPU). The paper gives no step count; the
reference trains "until stopped" (max 10,000 epochs), so `optim.steps` (200,000 here, 13
epochs of 2.5 x 10^5 keyframes at batch 16) is a budget to adjust, not a known convergence point.
The prepared cache at 240x320 holds about 2.4 MB per keyframe (float32 triangulation, normals,
GT; uint8 image), so ~600 GB for 2.5 x 10^5 keyframes: choose the stride for your disk.
"""

from ml_collections import config_dict

from experiments.configs import paper


def get_config() -> config_dict.ConfigDict:
    c = paper.get_config()
    c.name = "scannet"
    c.data.train = "dataset:/data/scannet:train:10"
    c.data.eval = ""  # evaluate.py DATASET --split test scores the test scenes
    c.data.calibrate = "dataset:/data/scannet:val:20"  # sigma's post-hoc scale: the val scenes
    c.data.offsets = (-10, -5, 5, 10)  # 30 Hz frames: views 1/6 and 1/3 s from the keyframe
    c.data.loader_workers = 4
    c.optim.steps = 200_000
    c.loop.checkpoint_every = 2000
    return c
