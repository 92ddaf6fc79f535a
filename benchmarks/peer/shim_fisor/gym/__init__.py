"""Stands in for ``gym`` under FISOR's code, which imports it for its spaces and seeding only:
gym has no release on the package index that installs on Python 3.11, gymnasium has both."""

import sys

from gymnasium import *  # noqa: F401,F403
from gymnasium import spaces, utils, wrappers  # noqa: F401

sys.modules[__name__ + ".spaces"] = spaces
sys.modules[__name__ + ".utils"] = utils
sys.modules[__name__ + ".utils.seeding"] = utils.seeding
sys.modules[__name__ + ".wrappers"] = wrappers
