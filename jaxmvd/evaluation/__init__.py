"""Evaluation of the pipeline on any sequence: rows, uncertainty tables, figures."""

from jaxmvd.evaluation.refined import (
    KeyframeResults,
    evaluate_ranges,
    format_tables,
    json_summary,
    run_keyframes,
    summarize,
)

__all__ = ["KeyframeResults", "evaluate_ranges", "format_tables", "json_summary", "run_keyframes",
           "summarize"]
