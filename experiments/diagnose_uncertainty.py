"""How much of the oracle's gain could other uncertainty rankings earn? A diagnostic.

    python experiments/diagnose_uncertainty.py --checkpoint runs/shared_global_sigma \
        hololens_dvmvs:150:200 7scenes_redkitchen:400:500

For each frame range (keyframes and views inside it, fixed offsets, the checkpoint's flow and
normal source, built as training builds them) it runs the trained DRN on every keyframe and on
its mirror image, pools the scored pixels (GT and a triangulated depth, as `evaluate.py`) and
prints each ranking's share of the oracle's RMSE gain at 90 % kept, 1 - rmse_kept(90) /
rmse_kept(100) over the oracle's:

- predicted sigma (what `evaluate.py` reports), and sigma averaged over the flip pair;
- flip disagreement |d - mirror(d(mirror x))|, and sqrt(sigma^2 + disagreement^2);
- the change over the IRM steps, abs(d_K - d_0);
- the keyframe oracle: every pixel ranked by its keyframe's true RMSE (knows which keyframes
  are bad, nothing within one), and that RMSE times sigma over its keyframe's median sigma.

With `--refit-head STEPS --refit-on RANGE` it then re-fits the uncertainty head alone (depth
frozen: only `depth_output_uncertainty`'s conv weights move) for STEPS Adam steps of the
checkpoint's Laplace loss on RANGE's keyframes and their mirror images (normally the training
frames), and prints the table again, RANGE included: does a head fitted longer on frames the
depth has seen rank the errors of unseen frames better?

    python experiments/diagnose_uncertainty.py --checkpoint runs/ens_med_abs_s0 embedded:150:200 \
        --refit-head 400 --refit-on embedded:0:140
"""

from __future__ import annotations

import argparse

import numpy as np

from jaxmvd.data.keyframes import parse_ranges
from jaxmvd.inference.load import load_members
from jaxmvd.studies.uncertainty import (
    keyframe_inputs,
    pooled_pixels,
    range_name,
    rankings,
    refit_examples,
    refit_uncertainty_head,
)


def print_table(table: dict) -> None:
    names = list(next(iter(table.values())))
    print("\n| ranking | " + " | ".join(table) + " |\n|---|" + "---|" * len(table))
    for n in names:
        print(f"| {n} | " + " | ".join(f"{100 * t[n]:.1f} %" for t in table.values()) + " |")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", required=True, help="a training WORKDIR")
    ap.add_argument("ranges", nargs="+", help="frame ranges SEQ:START:STOP")
    ap.add_argument("--no-progress", action="store_true")
    ap.add_argument("--refit-head", type=int, default=0, metavar="STEPS",
                    help="then re-fit the uncertainty head alone for STEPS steps on --refit-on")
    ap.add_argument("--refit-on", help="the frame range SEQ:START:STOP to re-fit the head on")
    ap.add_argument("--refit-lr", type=float, default=1e-3)
    args = ap.parse_args(argv)
    if args.refit_head and not args.refit_on:
        ap.error("--refit-head needs --refit-on (the frames to fit the head on)")
    (member,) = load_members([args.checkpoint])
    model, variables, meta, raft = member.model, member.variables, member.meta, member.raft
    ranges = [r for spec in args.ranges for r in parse_ranges(spec)]

    inputs = {}  # the ranges' DRN inputs, built once (the re-fit scores its ranges twice)

    def table_of(v, rs):
        table = {}
        for r in rs:
            name = range_name(r)
            if name not in inputs:
                inputs[name] = keyframe_inputs(meta, raft, member.normal_network, r, not args.no_progress)
            table[name], oracle = rankings(pooled_pixels(model, v, meta, inputs[name]))
            print(f"{name}: the oracle gains {100 * oracle:.1f} % of the RMSE at 90 % kept")
        return table

    if not args.refit_head:
        print_table(table_of(variables, ranges))
        return
    refit_ranges = list(parse_ranges(args.refit_on))
    print("as trained:")
    print_table(table_of(variables, refit_ranges + ranges))
    examples = [e for r in refit_ranges
                for e in refit_examples(model, variables, inputs[range_name(r)])]
    refitted, losses = refit_uncertainty_head(model, variables, examples, args.refit_head,
                                              meta["optim"]["loss_error"], args.refit_lr)
    quarter = max(1, len(losses) // 4)
    print(f"\nre-fitted the uncertainty head: {args.refit_head} steps on {len(examples)} examples; "
          f"mean loss of the first / last {quarter} steps {np.mean(losses[:quarter]):.4f} / "
          f"{np.mean(losses[-quarter:]):.4f}")
    print_table(table_of(refitted, refit_ranges + ranges))


if __name__ == "__main__":
    main()
