"""The servo model: friction, the LPV servo and the config that describes it."""

from __future__ import annotations
