"""The vehicle model: parameters, rotations, eq. (1), actuators, fast kernels."""
