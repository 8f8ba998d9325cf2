"""Hypothesis strategies shared by the filter's property tests."""

from hypothesis import strategies as st
import numpy as np
from quad_cbf_ros.core.model.dynamics import State

FINITE = {'allow_nan': False, 'allow_infinity': False}


def states_in(box, inset_m=0.02):
    """
    Return a strategy of flat states (13,) with the position inside ``box``.

    Position at least ``inset_m`` (m) inside every face, velocity up to
    1.5 m/s per axis, any attitude (a quaternion normalised from a draw of
    norm > 0.1), body rates up to 4 rad/s per axis.
    """
    return st.tuples(
        st.tuples(*[st.floats(lo + inset_m, hi - inset_m, **FINITE)
                    for lo, hi in zip(box.min_m, box.max_m)]),
        st.tuples(*[st.floats(-1.5, 1.5, **FINITE)] * 3),
        st.tuples(*[st.floats(-1.0, 1.0, **FINITE)] * 4).filter(
            lambda q: np.linalg.norm(q) > 0.1),
        st.tuples(*[st.floats(-4.0, 4.0, **FINITE)] * 3),
    ).map(lambda t: State(t[0], t[1], t[2], t[3]).to_array())


def nominal_inputs():
    """
    Return a strategy of nominal commands (4,), partly outside the inputs.

    Thrust -5..45 N, roll/pitch torque +-6 N m, yaw torque +-0.05 N m: beyond
    the IF750A's box on every axis.
    """
    return st.tuples(
        st.floats(-5.0, 45.0, **FINITE),
        st.floats(-6.0, 6.0, **FINITE), st.floats(-6.0, 6.0, **FINITE),
        st.floats(-0.05, 0.05, **FINITE)).map(np.array)
