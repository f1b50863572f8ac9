"""Studies built on training and inference: the IRM variant comparison (`irm_comparison`, behind
experiments/compare_irm.py) and the uncertainty diagnostics (`uncertainty`, behind
experiments/diagnose_uncertainty.py)."""
