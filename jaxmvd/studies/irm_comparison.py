"""The IRM variant comparison behind `python experiments/compare_irm.py`.

Every variant is trained with the same data, steps, seeds and DRN width (`train_run` with
only the IRM changed), then evaluated on the same held-out frames. On top of the metric table:
RMSE at every IRM step, the weighted LS cost C before and after each step, training-step time,
peak memory and inference time against K (with and without remat), and the outer-loss
gradients of `grad` vs `grad_fo` and of the solver's two adjoints on the same batches.

Variants: the `jaxmvd.models.irm` registry names, with the solver split by adjoint:
`solver` (RecursiveCheckpointAdjoint) and `solver_implicit` (ImplicitAdjoint). `none` has K = 0.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import copy
import json
import os
import statistics
import threading
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jaxmvd.checkpoint import Checkpointer, drn_model
from jaxmvd.evaluation.refined import evaluate_ranges
from jaxmvd.inference.load import load_trained
from jaxmvd.metrics import depth_metrics
from jaxmvd.models import DRN, init_variables
from jaxmvd.pipeline import make_refiner
from jaxmvd.train.core import create_train_state, loss_gradient, make_train_step
from jaxmvd.train.data import DRNBatches, training_examples
from jaxmvd.train.drn import drn_loss_fn, drn_optimizer
from jaxmvd.train.experiment import TrainedRun, drn_stage, prepared_training, train_run, training_drn
from jaxmvd.train.logging import read_metrics
from jaxmvd.train.settings import apply_compile_settings, settings_from_dict
from jaxmvd.xla_cache import host_cache_dir

TABLE_METRICS = ("rmse", "abs_rel", "delta_1.25", "ause")
COST_METRICS = ("train_step_s", "peak_mib", "inference_s")


VARIANTS = ("surrogate", "grad", "grad_fo", "solver", "solver_implicit", "none")


def compare_section(config: dict) -> dict:
    """The comparison's settings: config["compare"] (popped), or for a config without one (e.g.
    smoke) every variant once at the config's K with one seed."""
    compare = config.pop("compare", None)
    if compare is None:
        k = config["model"]["iterations"]
        # costs=False: a smoke comparison checks the machinery; measuring step time and memory
        # compiles every variant's train step once more (about 4 of its minutes on 2 CPU cores).
        compare = dict(variants=VARIANTS, ks=(k,), extra_ks={}, seeds=(config.get("seed", 0),),
                       timing_ks=(k,), remat=(False,), timing_repeats=1, gradient_batches=1, costs=False)
        # One checkpoint per run, at its end: each save costs about a second, and nothing here
        # reads the intermediate ones.
        config["loop"] = {**config.get("loop", {}), "checkpoint_every": config["optim"]["steps"]}
        # Such runs are short, mostly compiling (single-threaded) and tracing (Python): one
        # process more than cores keeps the cores busy (smoke: 185 s against 194 s with 2 on
        # 2 cores, measured one after the other).
        if jax.default_backend() == "cpu":
            compare["jobs"] = (os.cpu_count() or 1) + 1
    compare.setdefault("costs", True)
    compare.setdefault("jobs", default_jobs())
    return compare


def default_jobs() -> int:
    """Runs trained side by side: 2 on a CPU host with 2+ cores (most of a small run is XLA
    compiling, one core each), 1 on an accelerator (one device, and its memory, per process)."""
    return 2 if jax.default_backend() == "cpu" and (os.cpu_count() or 1) >= 2 else 1


def run_comparison(workdir: Path, config: dict, compare: dict, with_costs: bool | None = None) -> Path:
    """Train and evaluate every (variant, K, seed) of `compare` on `config`'s data, measure costs
    (`with_costs`, default compare["costs"]) and gradients, and write WORKDIR/compare_irm.md,
    compare_irm.json and the plots. Runs and gradient pairs go `compare["jobs"]` at a time, each
    in its own process; costs are measured one at a time in this one (they are timings). Finished
    runs, costs and gradients are cached in WORKDIR: a re-run does only what is missing."""
    workdir = Path(workdir)
    t_start = time.perf_counter()
    with_costs = compare.get("costs", True) if with_costs is None else with_costs
    jobs = int(compare.get("jobs", 1))
    pairs = runs_of(compare)
    print(f"{len(pairs)} (variant, K) pairs x {len(compare['seeds'])} seed(s) -> {workdir}, "
          f"{jobs} at a time", flush=True)
    compile_cache = _share_compiles(workdir)
    with _worker_pool(jobs, compile_cache) or contextlib.nullcontext() as pool:
        settings = settings_from_dict({**config, "data": {**config["data"], "eval": ""}})
        # Every variant's init runs the trunk's program (DRN.init_parts): compiled here, beside
        # the data preparation and the workers' start, then read from the cache by all of them.
        apply_compile_settings(settings)  # as the runs compile
        warm = threading.Thread(target=_compile_trunk_init, args=(settings,))
        warm.start()
        # The training data first, here: the runs then read the same cache.
        examples = training_examples(settings.data.train, settings.data, workdir / "cache", progress=False)
        batches = DRNBatches(examples, settings.optim.batch_size, 0, False)
        warm.join()
        width = config["model"]["width"]
        checkpoints = compare.get("checkpoint_curve", False)
        tasks = [(train_and_evaluate, (workdir, config, variant, k, seed), {"checkpoints": checkpoints})
                 for seed in compare["seeds"] for variant, k in pairs]
        # The outer-loss gradient pairs at the first seed's trained parameters of their first variant:
        # each starts once both runs are done (their gradient programs are then in the compilation
        # cache), in the same worker processes as the runs.
        gradients_file = workdir / "gradients.json"
        gradients = json.loads(gradients_file.read_text()) if gradients_file.is_file() else []
        k0, seed0 = compare["ks"][0], compare["seeds"][0]
        run_index = {t[1][2:]: i for i, t in enumerate(tasks)}
        dependents = [] if gradients else [
            ((run_index[a, k0, seed0], run_index[b, k0, seed0]),
             (_gradient_pair, (workdir, config, a, b, k0, seed0, compare["gradient_batches"]), {}))
            for a, b in GRADIENT_PAIRS if a in compare["variants"] and b in compare["variants"]]
        runs, pair_results = _run_all(tasks, pool, dependents)
    if dependents:
        gradients = pair_results
        gradients_file.write_text(json.dumps(gradients, indent=2, default=float) + "\n")
    table = aggregate(runs)

    # Costs are cached in WORKDIR like the runs and gradients: a re-run measures only what is missing.
    costs_file = workdir / "costs.json"
    cached = json.loads(costs_file.read_text()) if costs_file.is_file() else {}
    costs = {}
    for variant in compare["variants"] if with_costs else ():
        ks = (0,) if variant == "none" else (
            compare["timing_ks"] if variant in ("surrogate", "grad") else tuple(compare["ks"]))
        for k in ks:
            for remat in ([False] if variant == "none" else compare["remat"]):
                key = f"{variant}_K{k}_{'remat' if remat else 'plain'}"
                if key in cached:
                    c = {m: cached[key][m] for m in COST_METRICS}
                else:
                    # The trained run's variables (no init to compile; they do not depend on K).
                    trained = _trained_run(workdir, compare, variant)
                    variables = load_trained(trained)[1] if trained is not None else None
                    c = measure_costs(variant, k, batches(0), width, remat, compare["timing_repeats"],
                                      variables=variables)
                    print(f"cost {variant} K={k} remat={remat}: {c}", flush=True)
                costs[key] = {"variant": variant, "K": k, "remat": remat, **c}
                costs_file.write_text(json.dumps({**cached, **costs}, indent=2) + "\n")
                entry = table.get(variant, {}).get(str(k))
                if entry is not None and not remat:
                    entry.update(c)
    elapsed = time.perf_counter() - t_start
    header = (f"IRM variants: {width} DRN at {config['data']['size'][0]}x{config['data']['size'][1]}, "
              f"{config['optim']['steps']} steps of batch {config['optim']['batch_size']}, "
              f"train {config['data']['train']}, held-out {config['data']['eval']}, seeds "
              f"{list(compare['seeds'])}, {jax.device_count()} device(s); this invocation "
              f"{elapsed / 60:.1f} min. Mean ± standard deviation over seeds.")
    report = markdown(table, costs, gradients, header)
    (workdir / "compare_irm.md").write_text(report)
    (workdir / "compare_irm.json").write_text(json.dumps(
        {**table, "_costs": costs, "_gradients": gradients}, indent=2, default=float) + "\n")
    figures = plots(table, costs, gradients, workdir)
    print(report)
    print(f"wrote {workdir}/compare_irm.md, compare_irm.json and {len(figures)} plots")
    return workdir / "compare_irm.json"


def _share_compiles(workdir: Path) -> str:
    """The persistent compilation cache of this comparison's processes: the one configured
    (e.g. JAX_COMPILATION_CACHE_DIR), else WORKDIR/xla_cache/HOST (`jaxmvd.xla_cache`: a
    WORKDIR moved to a host with another instruction set starts a new folder). Variants with
    the same variables share their init program (DRN.for_init) and those that differ only in
    their backward pass (grad and grad_fo, the solver's two adjoints) their evaluation program:
    one compiles, the other reads it."""
    cache = jax.config.jax_compilation_cache_dir or host_cache_dir(Path(workdir) / "xla_cache")
    jax.config.update("jax_compilation_cache_dir", cache)
    return cache


def _compile_trunk_init(settings) -> None:
    """Compile (into the compilation cache) the init program of the trunk that every variant's
    DRN shares, as the runs will (settings applied): one keyframe's channels."""
    model = training_drn(settings).clone(irm="none")
    stand_in = [jnp.zeros((1, 32, 32, c)) for c in (3, 3, 1, 2)]
    init_variables(model, jax.random.key(settings.seed), *stand_in)


def _worker_pool(jobs: int, compile_cache: str):
    """`jobs` fresh processes (spawned: JAX does not survive a fork), started now, so that their
    imports (JAX, Flax, orbax, the TensorBoard writer: seconds each) overlap with this process's
    data preparation; None for jobs <= 1."""
    if jobs <= 1:
        return None
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    pool = ProcessPoolExecutor(max_workers=jobs, mp_context=multiprocessing.get_context("spawn"),
                               initializer=_start_worker, initargs=(compile_cache,))
    for _ in range(jobs):  # each submit to a pool with no idle worker spawns one
        pool.submit(int)
    return pool


def _start_worker(compile_cache: str):
    jax.config.update("jax_compilation_cache_dir", compile_cache)  # before anything compiles
    import tensorboardX  # noqa: F401  (imported by the first run's MetricsLog otherwise)


def _run_all(tasks: list, pool, dependents: list = ()) -> tuple[list, list]:
    """([fn(*args, **kwargs) for fn, args, kwargs in tasks], the same of `dependents`), in `pool`'s
    processes (None: here, one after another). A dependent ((i, ...), task) starts once those
    tasks have finished. The slowest variants start first, so that the last ones running side by
    side are short; the results keep the order given."""
    if pool is None:
        return [fn(*a, **kw) for fn, a, kw in tasks], [fn(*a, **kw) for _, (fn, a, kw) in dependents]
    order = sorted(range(len(tasks)), key=lambda i: _START_ORDER.get(tasks[i][1][2], 2))
    futures = {i: pool.submit(tasks[i][0], *tasks[i][1], **tasks[i][2]) for i in order}
    later, waiting = {}, dict(enumerate(dependents))
    while waiting:  # each dependent is queued (behind the runs not yet started) once its runs are done
        for j, (needs, (fn, a, kw)) in list(waiting.items()):
            if all(futures[i].done() for i in needs):
                for i in needs:
                    futures[i].result()  # a failed run fails here
                later[j] = pool.submit(fn, *a, **kw)
                del waiting[j]
        running = [futures[i] for needs, _ in waiting.values() for i in needs if not futures[i].done()]
        if running:
            concurrent.futures.wait(running, return_when=concurrent.futures.FIRST_COMPLETED)
    return ([futures[i].result() for i in range(len(tasks))],
            [later[j].result() for j in range(len(dependents))])


# Tasks are (fn, (workdir, config, variant, ...), kwargs). The solver's runs take longest (its
# optimistix loop compiles slowest), "none" shortest. A variant that shares its programs with
# another (solver_implicit with solver, grad_fo with grad: the same init, the same forward pass)
# starts after it, so that it reads them from the compilation cache instead of compiling them
# at the same time.
_START_ORDER = {"solver": 0, "surrogate": 0, "solver_implicit": 1, "grad": 1, "grad_fo": 2, "none": 3}
GRADIENT_PAIRS = (("grad", "grad_fo"), ("solver", "solver_implicit"))


def _trained_run(workdir: Path, compare: dict, variant: str) -> Path | None:
    """A finished run of `variant` (any K, the first seed), or None."""
    for v, k in runs_of(compare):
        run_dir = Path(workdir) / "runs" / f"{v}_K{k}_seed{compare['seeds'][0]}"
        if v == variant and (run_dir / "compare.json").is_file():
            return run_dir
    return None


def _gradient_pair(workdir: Path, config: dict, a: str, b: str, k: int, seed: int, num_batches: int) -> dict:
    """`gradient_agreement` of variants a and b at a's trained parameters (run a_K{k}_seed{seed}),
    on the runs' first `num_batches` training batches. Each gradient is its run's own (the same
    network, loss and batches: `drn_stage`), whose program that run's split train step compiled:
    read from the comparison's compilation cache rather than compiled again (at smoke size,
    about 20 s of compiling per variant)."""
    workdir = Path(workdir)
    _, variables, _, _ = load_trained(workdir / "runs" / f"{a}_K{k}_seed{seed}")
    # On the device, as the training state is (host arrays would make another program).
    variables = jax.device_put(variables, jax.local_devices()[0])
    settings = {v: settings_from_dict(_run_config(config, v, k, seed)) for v in (a, b)}
    apply_compile_settings(settings[a])
    # Both runs read the same prepared data with the same seed, so the same batches.
    train = prepared_training(settings[a], workdir / "runs" / f"{a}_K{k}_seed{seed}", workdir / "cache")
    gradients = {}
    for variant, s in settings.items():
        _, loss_fn_for, batches = drn_stage(s, train)
        gradients[variant] = loss_gradient(loss_fn_for(None))
    return gradient_agreement(variables, gradients, [batches(i) for i in range(num_batches)])


def model_settings(variant: str) -> dict:
    """The config.model entries of a comparison variant."""
    if variant == "solver_implicit":
        return {"irm": "solver", "solver_adjoint": "implicit"}
    if variant == "solver":
        return {"irm": "solver", "solver_adjoint": "recursive"}
    return {"irm": variant}


def runs_of(compare: dict) -> list[tuple[str, int]]:
    """(variant, K) pairs: every variant at compare["ks"], plus compare["extra_ks"][variant]."""
    out = []
    for variant in compare["variants"]:
        ks = (0,) if variant == "none" else tuple(compare["ks"]) + tuple(compare["extra_ks"].get(variant, ()))
        out += [(variant, k) for k in sorted(set(ks))]
    return out


def _run_config(base: dict, variant: str, k: int, seed: int) -> dict:
    c = copy.deepcopy(base)
    c["model"].update(model_settings(variant), iterations=max(k, 1), eval_iterations=0)
    c["seed"] = seed
    c["data"]["eval"] = ""  # evaluated below, with the per-step outputs
    # No post-hoc sigma scale: the comparison ranks by sigma (AUSE), which a scale leaves alone.
    c["data"]["calibrate"] = ""
    c["figures"] = False
    # Two programs per step: the gradient pairs then read the gradient ones from the compilation cache.
    c["loop"] = {**c.get("loop", {}), "split_step": True}
    return c


def _held_out(run_dir: Path, c: dict, base: dict, step: int | None = None, trained: TrainedRun | None = None):
    """(summaries, results) of the checkpoint `step` (default: the last; or the run just `trained`,
    without reading it back) on the held-out ranges."""
    if trained is not None:
        model, variables, meta, raft = (drn_model(trained.meta, evaluation=True), trained.variables,
                                        trained.meta, trained.raft)
    else:
        model, variables, meta, raft = load_trained(run_dir, step)
    d = settings_from_dict({**c, "data": {**c["data"], "eval": base["data"]["eval"]}}).data
    refiner = make_refiner(model, variables, normal_source=meta["data"]["normals"])
    return evaluate_ranges(refiner, d.eval, size=d.size, policy=d.policy, offsets=d.offsets,
                           num_views=d.num_views, flow=d.flow, baseline=meta["baseline"], raft=raft,
                           sigma_relative=meta["optim"]["loss_error"] == "relative", progress=False)


def _rmse_during_training(run_dir: Path, c: dict, base: dict, final: dict) -> dict:
    """{step: held-out RMSE (mean over sequences)} of every checkpoint the run kept: whether the
    held-out error had stopped moving when training ended (the training loss alone cannot say:
    its log-sigma term keeps falling as the network grows confident)."""
    ckpt = Checkpointer(run_dir / "checkpoints")
    steps = sorted(ckpt.manager.all_steps())
    ckpt.close()
    out = {}
    for step in steps[:-1]:
        summaries, _ = _held_out(run_dir, c, base, step)
        out[str(step)] = float(np.mean([s["refined"]["rmse"] for s in summaries.values()]))
    out[str(steps[-1])] = float(np.mean([s["rmse"] for s in final.values()]))
    return out


def train_and_evaluate(workdir: Path, base: dict, variant: str, k: int, seed: int, log=print,
                       checkpoints: bool = False) -> dict:
    """Train one (variant, K, seed) in WORKDIR/runs/NAME (resumable) and evaluate it on the
    held-out ranges (with `checkpoints`, also at every kept checkpoint); the result is cached in
    NAME/compare.json."""
    name = f"{variant}_K{k}_seed{seed}"
    run_dir = Path(workdir) / "runs" / name
    done = run_dir / "compare.json"
    c = _run_config(base, variant, k, seed)
    if done.is_file():
        out = json.loads(done.read_text())
        if checkpoints and "rmse_at_step" not in out:  # cached without them: add them
            out["rmse_at_step"] = _rmse_during_training(run_dir, c, base, out["sequences"])
            done.write_text(json.dumps(out, indent=2) + "\n")
        log(f"[{name}] done before: {done}")
        return out
    settings = settings_from_dict(c)
    t0 = time.perf_counter()
    trained = train_run(run_dir, settings, cache_dir=Path(workdir) / "cache")
    train_s = time.perf_counter() - t0
    summaries, results = _held_out(run_dir, c, base, trained=trained)
    out = {"variant": variant, "K": k, "seed": seed, "train_wall_s": train_s,
           "final_loss": _final_loss(run_dir), "sequences": {}}
    for res in results:
        s = summaries[res.name]
        scored = (res.gt_depth > 0) & (res.tri_depth > 0)
        steps = [depth_metrics(res.depth[:, j], res.gt_depth, scored)["rmse"]
                 for j in range(res.depth.shape[1])]
        cost = res.extra.get("irm_cost")
        out["sequences"][res.name] = {
            **{m: float(s["refined"][m]) for m in s["refined"]},
            "ause": float(s["uncertainty"]["ause"]),
            "triangulated_rmse": float(s["triangulated"]["rmse"]),
            "rmse_per_step": [float(x) for x in steps],
            "irm_cost": [] if cost is None or cost.size == 0 else np.mean(cost, axis=0).tolist(),  # [K, 2]
            "converged_pct": (100.0 if cost is None or cost.size == 0
                              else float(100 * np.mean(res.extra["irm_converged"]))),
        }
    if checkpoints:
        out["rmse_at_step"] = _rmse_during_training(run_dir, c, base, out["sequences"])
    done.write_text(json.dumps(out, indent=2) + "\n")
    log(f"[{name}] " + ", ".join(f"{n}: rmse {v['rmse']:.3f} abs_rel {v['abs_rel']:.3f}"
                                 for n, v in out["sequences"].items()))
    return out


def _final_loss(run_dir: Path) -> float:
    records = read_metrics(run_dir / "metrics.jsonl")
    tail = [r["loss"] for r in records[-50:]]
    return float(np.mean(tail)) if tail else float("nan")


def aggregate(runs: list[dict]) -> dict:
    """{variant: {K: {metric: mean over seeds and sequences, "spread": {metric: std over seeds},
    "seeds": n, ...}}}."""
    grouped: dict = {}
    for r in runs:
        grouped.setdefault(r["variant"], {}).setdefault(str(r["K"]), []).append(r)
    out = {}
    for variant, by_k in grouped.items():
        out[variant] = {}
        for k, rs in by_k.items():
            per_seed = []
            for r in rs:
                seqs = list(r["sequences"].values())
                per_seed.append({m: float(np.mean([s[m] for s in seqs])) for m in seqs[0]
                                 if not isinstance(seqs[0][m], list)})
                per_seed[-1]["final_loss"] = r["final_loss"]
            metrics = {m: float(np.mean([p[m] for p in per_seed])) for m in per_seed[0]}
            spread = {m: float(np.std([p[m] for p in per_seed])) for m in per_seed[0]}
            seq0 = [list(r["sequences"].values())[0] for r in rs]
            metrics["rmse_per_step"] = np.mean([s["rmse_per_step"] for s in seq0], axis=0).tolist()
            metrics["irm_cost"] = (np.mean([s["irm_cost"] for s in seq0], axis=0).tolist()
                                   if seq0[0]["irm_cost"] else [])
            at_step = [r.get("rmse_at_step", {}) for r in rs]
            common = sorted(set.intersection(*(set(a) for a in at_step)), key=int)
            metrics["rmse_at_step"] = {st: float(np.mean([a[st] for a in at_step])) for st in common}
            out[variant][k] = {**metrics, "spread": spread, "seeds": len(rs)}
    return out


# --- costs: step time, memory, inference ------------------------------------------------------------

def _timed(fn, repeats: int) -> float:
    jax.block_until_ready(fn())
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def measure_costs(variant: str, k: int, batch: dict, width: str, remat: bool, repeats: int = 3,
                  variables: dict | None = None) -> dict:
    """Median train-step time (global batch of `batch`), XLA's peak temporaries of that step
    (MiB) and the median inference time of one keyframe, for a variant at K, with `variables`
    (default: freshly initialised; the values do not change the costs)."""
    m = model_settings(variant)
    kwargs = {"solver_adjoint": m.get("solver_adjoint", "recursive")}
    model = DRN(irm=m["irm"], iterations=max(k, 1), config=width, remat=remat, **kwargs)
    x = {key: jnp.asarray(batch[key]) for key in ("image", "normals", "tri_depth", "confidence", "gt_depth")}
    if variables is None:
        variables = init_variables(model, jax.random.key(0), x["image"][:1], x["normals"][:1],
                                   x["tri_depth"][:1], x["confidence"][:1])
    optimizer = drn_optimizer(1e-4)
    step = make_train_step(drn_loss_fn(model, "laplace", "relative"), optimizer, loss_reduction="sum",
                           donate=False)
    state = create_train_state(variables, optimizer)
    compiled = step.lower(state, x).compile()
    memory = compiled.memory_analysis()
    train_s = _timed(lambda: compiled(state, x), repeats)
    eval_model = model.clone(remat=False)
    infer = jax.jit(eval_model.apply).lower(variables, x["image"][:1], x["normals"][:1], x["tri_depth"][:1],
                                            x["confidence"][:1]).compile()
    inference_s = _timed(lambda: infer(variables, x["image"][:1], x["normals"][:1], x["tri_depth"][:1],
                                       x["confidence"][:1]), repeats)
    return {"train_step_s": train_s, "peak_mib": memory.temp_size_in_bytes / 2**20,
            "inference_s": inference_s}


# --- outer-loss gradients of variants that share parameters ------------------------------------------

def gradient_agreement(variables, gradients: dict, batches) -> dict:
    """Cosine similarity and norm ratio |g_b| / |g_a| of the outer-loss gradients of two variants
    with the same parameters (grad vs grad_fo; solver vs solver_implicit), per batch, and their
    medians. gradients: {variant_a: fn, variant_b: fn}, each `loss_gradient` of its variant's loss,
    `fn(params, batch_stats, batch) -> ((loss, aux), grads)`."""
    (variant_a, variant_b), grads = list(gradients), {}
    for v, fn in gradients.items():
        grads[v] = [fn(variables["params"], variables.get("batch_stats", {}), b)[1] for b in batches]
    cosines, ratios = [], []
    for ga, gb in zip(grads[variant_a], grads[variant_b]):
        a = np.concatenate([np.ravel(x) for x in jax.tree_util.tree_leaves(ga)])
        b = np.concatenate([np.ravel(x) for x in jax.tree_util.tree_leaves(gb)])
        cosines.append(float(a @ b / max(np.linalg.norm(a) * np.linalg.norm(b), 1e-30)))
        ratios.append(float(np.linalg.norm(b) / max(np.linalg.norm(a), 1e-30)))
    return {"pair": [variant_a, variant_b], "cosine": cosines, "norm_ratio": ratios,
            "cosine_median": statistics.median(cosines), "norm_ratio_median": statistics.median(ratios)}


# --- reporting ------------------------------------------------------------------------------------

def _fmt(entry: dict, metric: str) -> str:
    value, spread = entry.get(metric), entry.get("spread", {}).get(metric)
    if value is None:
        return "-"
    digits = 1 if metric.startswith("delta") else 3
    with_spread = spread is not None and entry["seeds"] > 1
    return f"{value:.{digits}f}" + (f" ± {spread:.{digits}f}" if with_spread else "")


def markdown(table: dict, costs: dict, gradients: list[dict], header: str) -> str:
    lines = [header, "", "| variant | K | RMSE | abs_rel | δ<1.25 (%) | AUSE | final train loss | "
             "C after / before (mean over steps) | solves converged (%) | seeds |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for variant, by_k in table.items():
        for k in sorted(by_k, key=int):
            e = by_k[k]
            cost = e["irm_cost"]
            ratio = (f"{np.mean([a / b for b, a in cost if b > 0]):.3f}" if cost else "-")
            cells = [_fmt(e, m) for m in ("rmse", "abs_rel", "delta_1.25", "ause", "final_loss")]
            lines.append(f"| {variant} | {k} | {' | '.join(cells)} | {ratio} | "
                         f"{e.get('converged_pct', 100):.0f} | {e['seeds']} |")
    triangulated = [e["triangulated_rmse"] for by_k in table.values() for e in by_k.values()]
    if triangulated:
        lines.append(f"\nTriangulated (DIS) RMSE on the same pixels: {np.mean(triangulated):.3f}.")
    lines += ["", "RMSE at every IRM step (k = 0 is the initial heads' output):", "",
              "| variant | K | RMSE per step |", "|---|---|---|"]
    for variant, by_k in table.items():
        for k in sorted(by_k, key=int):
            lines.append(f"| {variant} | {k} | {' → '.join(f'{x:.3f}' for x in by_k[k]['rmse_per_step'])} |")
    at_steps = sorted({st for by_k in table.values() for e in by_k.values()
                       for st in e.get("rmse_at_step", {})}, key=int)
    if at_steps:
        lines += ["", "Held-out RMSE at the kept checkpoints (mean over seeds): had it stopped moving?", "",
                  "| variant | K | " + " | ".join(f"step {st}" for st in at_steps) + " | last change |",
                  "|---|---|" + "---|" * (len(at_steps) + 1)]
        for variant, by_k in table.items():
            for k in sorted(by_k, key=int):
                r = by_k[k].get("rmse_at_step", {})
                cells = [f"{r[st]:.3f}" if st in r else "-" for st in at_steps]
                have = [r[st] for st in at_steps if st in r]
                change = f"{have[-1] - have[-2]:+.3f}" if len(have) > 1 else "-"
                lines.append(f"| {variant} | {k} | {' | '.join(cells)} | {change} |")
    if costs:
        lines += ["", "| variant | K | remat | train step (s) | peak XLA temporaries (MiB) | inference (s) |",
                  "|---|---|---|---|---|---|"]
        for key in sorted(costs):
            c = costs[key]
            remat = "yes" if c["remat"] else "no"
            lines.append(f"| {c['variant']} | {c['K']} | {remat} | {c['train_step_s']:.3f} | "
                         f"{c['peak_mib']:.0f} | {c['inference_s']:.3f} |")
    for g in gradients:
        lines.append(f"\nOuter-loss gradient, {g['pair'][1]} vs {g['pair'][0]} ({len(g['cosine'])} batches): "
                     f"cosine similarity median {g['cosine_median']:.4f} (min {min(g['cosine']):.4f}), "
                     f"norm ratio median {g['norm_ratio_median']:.3f}.")
    return "\n".join(lines) + "\n"


def _smoothed_losses(run_dirs: list[Path], window: int = 50) -> np.ndarray | None:
    """The seed-mean training loss of runs, as a moving average over `window` steps."""
    curves = [[r["loss"] for r in read_metrics(d / "metrics.jsonl")] for d in run_dirs
              if (d / "metrics.jsonl").is_file()]
    n = min((len(c) for c in curves), default=0)
    if n < window:
        return None
    mean = np.mean([c[:n] for c in curves], axis=0)
    return np.convolve(mean, np.ones(window) / window, mode="valid")


def plots(table: dict, costs: dict, gradients: list[dict], out_dir: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir = Path(out_dir)
    paths = []

    def save(fig, name):
        fig.tight_layout()
        paths.append(out_dir / name)
        fig.savefig(paths[-1], dpi=90)
        plt.close(fig)

    fig, axes = plt.subplots(1, 4, figsize=(18, 3.8))
    for ax, metric in zip(axes, TABLE_METRICS):
        for variant, by_k in table.items():
            ks = sorted(by_k, key=int)
            ax.errorbar([int(k) for k in ks], [by_k[k][metric] for k in ks],
                        yerr=[by_k[k]["spread"].get(metric, 0) for k in ks], marker="o", capsize=3,
                        label=variant)
        ax.set_xlabel("K (IRM steps)")
        ax.set_title(f"held-out {metric}")
    axes[0].legend(fontsize=8)
    save(fig, "compare_irm_metrics.png")

    fig, axes = plt.subplots(1, 2, figsize=(12, 3.8))
    for variant, by_k in table.items():
        for k in sorted(by_k, key=int):
            if int(k) == 0:
                continue
            e = by_k[k]
            axes[0].plot(range(len(e["rmse_per_step"])), e["rmse_per_step"], marker="o",
                         label=f"{variant} K={k}")
            if e["irm_cost"]:
                cost = np.asarray(e["irm_cost"])
                axes[1].plot(np.arange(len(cost)) + 1, cost[:, 1] / np.maximum(cost[:, 0], 1e-12), marker="o",
                             label=f"{variant} K={k}")
    axes[0].set_xlabel("IRM step k")
    axes[0].set_title("held-out RMSE at every step")
    axes[1].axhline(1.0, color="k", lw=0.8)
    axes[1].set_xlabel("IRM step k")
    axes[1].set_title("C after / C before the step (< 1: the step descends C)")
    axes[1].legend(fontsize=7)
    save(fig, "compare_irm_steps.png")

    # Training: had the curves flattened? The smoothed training loss and the held-out RMSE at
    # every kept checkpoint, seed means.
    fig, axes = plt.subplots(1, 2, figsize=(12, 3.8))
    for variant, by_k in table.items():
        for k in sorted(by_k, key=int):
            dirs = sorted((out_dir / "runs").glob(f"{variant}_K{k}_seed*"))
            curve = _smoothed_losses(dirs)
            if curve is not None:
                axes[0].plot(np.arange(len(curve)) + 50, curve, label=f"{variant} K={k}", lw=1)
            at = by_k[k].get("rmse_at_step", {})
            if at:
                steps = sorted(at, key=int)
                axes[1].plot([int(st) for st in steps], [at[st] for st in steps], marker="o",
                             label=f"{variant} K={k}")
    axes[0].set_xlabel("step")
    axes[0].set_title("training loss (50-step moving average, seed mean)")
    axes[1].set_xlabel("step")
    axes[1].set_title("held-out RMSE at the kept checkpoints")
    if axes[1].lines:  # none without compare.checkpoint_curve
        axes[1].legend(fontsize=7)
    save(fig, "compare_irm_training.png")

    if costs:
        fig, axes = plt.subplots(1, 3, figsize=(15, 3.8))
        for ax, metric in zip(axes, COST_METRICS):
            series: dict = {}
            for c in costs.values():
                series.setdefault((c["variant"], c["remat"]), []).append((c["K"], c[metric]))
            for (variant, remat), points in sorted(series.items()):
                points.sort()
                ax.plot(*zip(*points), marker="o", ls="--" if remat else "-",
                        label=f"{variant}{' remat' if remat else ''}")
            ax.set_xlabel("K")
            ax.set_title(metric)
        axes[0].legend(fontsize=7)
        save(fig, "compare_irm_costs.png")
    if gradients:
        fig, ax = plt.subplots(figsize=(6, 3.5))
        for i, g in enumerate(gradients):
            ax.scatter(np.full(len(g["cosine"]), i), g["cosine"], label="cosine")
            ax.scatter(np.full(len(g["norm_ratio"]), i + 0.2), g["norm_ratio"], marker="x",
                       label="norm ratio")
        ax.set_xticks(range(len(gradients)), [f"{g['pair'][1]}\nvs {g['pair'][0]}" for g in gradients])
        ax.axhline(1.0, color="k", lw=0.8)
        ax.set_title("outer-loss gradients on the same batches")
        save(fig, "compare_irm_gradients.png")
    return paths
