"""Post-hoc sigma models of a trained run (`python experiments/sigma_study.py`): would sigma be
calibrated, and rank the errors, on a source it never saw if it also used the triangulation's
own depth error?

Every model is fitted by the Laplace NLL on the run's calibration frames (its training source)
and scored on its own held-out frames and its transfer targets, on the depth of the run's gate;
e_tri is `jaxmvd.pipeline.triangulation_error` (residual / sqrt_hessian, at most the depth):

sigma = a hypot(sigma_net, b e_tri), a always fitted (the post-hoc scale), and b

- scale: 0 (the network's sigma and its ranking);
- weight:W: W, fixed (what `config.model.triangulation_sigma = W` does);
- fitted: fitted too.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import minimize_scalar

from jaxmvd.metrics import sparsification
from jaxmvd.metrics.uncertainty import fit_sigma_scale, laplace_coverage, laplace_nll
from jaxmvd.pipeline import triangulation_error
from jaxmvd.studies.gates import gate_depth

WEIGHTS = (0.25, 0.5, 1.0, 2.0, 4.0)


def scored_pixels(a: dict, tau: float) -> dict:
    """Per scored pixel (GT and a triangulated depth) of collected arrays `a`
    (`jaxmvd.studies.gates.collect`): the gated depth, its |error|, GT, the network's sigma, e_tri
    and the triangulation residual."""
    scored = (a["gt_depth"] > 0) & (a["tri_depth"] > 0)
    depth = gate_depth(a, "tri_rel", tau)[0][scored]  # the pipeline's gate (tau 0: none)
    return {"depth": depth, "gt": a["gt_depth"][scored], "err": np.abs(depth - a["gt_depth"][scored]),
            "sigma": a["sigma"][scored], "residual": a["residual"][scored],
            "e_tri": np.asarray(triangulation_error(a["tri_depth"], a["residual"],
                                                    a["sqrt_hessian"]))[scored]}


def fit(p: dict, model: str) -> dict:
    """{"a", "b"} of sigma = a hypot(sigma_net, b e_tri) for `model` on pixels `p`: b 0 ("scale"),
    W ("weight:W") or NLL-optimal ("fitted", a bounded search over log b); a NLL-optimal at that
    b (closed form)."""
    def scale_at(b):
        s = np.hypot(p["sigma"], b * p["e_tri"])
        return fit_sigma_scale(p["err"], s), s

    if model == "fitted":
        def nll(log_b):
            a, s = scale_at(np.exp(log_b))
            return laplace_nll(p["err"], a * s)

        b = float(np.exp(minimize_scalar(nll, bounds=(-7.0, 3.0), method="bounded").x))
    else:
        b = 0.0 if model == "scale" else float(model.split(":")[1])
    return {"a": scale_at(b)[0], "b": b}


def model_sigma(p: dict, params: dict) -> np.ndarray:
    """a hypot(sigma_net, b e_tri) on pixels `p`."""
    return params["a"] * np.hypot(p["sigma"], params["b"] * p["e_tri"])


def score(p: dict, sigma: np.ndarray) -> dict:
    """Coverage of the Laplace intervals (%), NLL and AUSE of `sigma` on pixels `p`."""
    return {"coverage": laplace_coverage(p["err"], sigma), "nll": laplace_nll(p["err"], sigma),
            "ause": sparsification(p["depth"], p["gt"], sigma)["ause"]}


def study(collected: dict[str, dict], tau: float, weights=WEIGHTS, fit_split: str = "calibrate") -> dict:
    """{"models": {model: {"a", "b"}}, "tau", split: {model: scores, "residual_ause", "e_tri_ause"}}."""
    pixels = {split: scored_pixels(a, tau) for split, a in collected.items()}
    models = ["scale", *(f"weight:{w:g}" for w in weights), "fitted"]
    params = {m: fit(pixels[fit_split], m) for m in models}
    report = {"models": params, "tau": tau}
    for split, p in pixels.items():
        report[split] = {m: score(p, model_sigma(p, params[m])) for m in models}
        report[split]["residual_ause"] = sparsification(p["depth"], p["gt"], p["residual"])["ause"]
        report[split]["e_tri_ause"] = sparsification(p["depth"], p["gt"], p["e_tri"])["ause"]
    return report


def format_report(report: dict) -> str:
    """Markdown: every model's coverage, NLL and AUSE on every split, with its fitted a (and b)."""
    lines = [f"gate {report['tau']:g}; a (and b) fitted on the calibration frames",
             "", "| split | sigma | a | b | 50 % | 80 % | 90 % | NLL | AUSE (residual's, e_tri's) |",
             "|---" * 9 + "|"]
    for split, rows in report.items():
        if split in ("models", "tau"):
            continue
        for m, prm in report["models"].items():
            s, c = rows[m], rows[m]["coverage"]
            lines.append(f"| {split} | {m} | {prm['a']:.3g} | {prm['b']:.3g} | {c['50']:.1f} | {c['80']:.1f} "
                         f"| {c['90']:.1f} | {s['nll']:.3f} | {s['ause']:.3f} ({rows['residual_ause']:.3f}, "
                         f"{rows['e_tri_ause']:.3f}) |")
    return "\n".join(lines)
