import os
import warnings

import pytest

os.environ.setdefault("MPLBACKEND", "Agg")


@pytest.fixture(autouse=True)
def _quiet_warnings():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        yield


class ScalarOnlySchedule:
    """A schedule that follows the EpsilonSchedule protocol but has no element-wise form."""

    value = 0.2

    def update(self, signals):
        return self.value

    def state_dict(self):
        return {}

    def load_state_dict(self, state):
        pass
