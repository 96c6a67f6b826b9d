"""A helper only `square` imports (inside its function): its code is part of square's fingerprint."""
import numpy as np


def as_float(values):
    return np.asarray(values, dtype=np.float64)
