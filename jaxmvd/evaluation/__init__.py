"""Evaluation of the pipeline on any sequence: rows, uncertainty tables, figures."""

from jaxmvd.data.keyframes import spread_keyframes
from jaxmvd.evaluation.refined import (
    KeyframeResults,
    format_tables,
    json_summary,
    run_keyframes,
    summarize,
)

__all__ = ["KeyframeResults", "format_tables", "json_summary", "run_keyframes", "spread_keyframes",
           "summarize"]
