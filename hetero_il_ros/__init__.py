"""hetero_il_ros: expertise estimation, optimality scoring and imitation from heterogeneous fleets."""

__version__ = "0.1.0"
