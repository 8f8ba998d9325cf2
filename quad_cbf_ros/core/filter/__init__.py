"""
The safety filter: barriers, input sets, observer, QP and the step.

The filter's public interface is re-exported here:
``from quad_cbf_ros.core.filter import SafetyFilter, FilterConfig``.
"""

from .safety_filter import (  # noqa: F401
    FilterConfig, FilterResult, FilterStatus, INPUT_MODELS, RECOVERIES,
    SafetyFilter, SOLVERS)
