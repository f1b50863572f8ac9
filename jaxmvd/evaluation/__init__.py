"""Evaluation of the pipeline on any sequence: rows, uncertainty tables, figures."""

from jaxmvd.evaluation.refined import (
    KEYFRAMES_HELP,
    KeyframeResults,
    format_tables,
    json_summary,
    parse_keyframes,
    run_keyframes,
    spread_keyframes,
    summarize,
)

__all__ = ["KEYFRAMES_HELP", "KeyframeResults", "format_tables", "json_summary", "parse_keyframes",
           "run_keyframes", "spread_keyframes", "summarize"]
