"""Experience collectors."""

from psvrl.collectors.factory import COLLECTORS, make_collector

__all__ = ["COLLECTORS", "make_collector"]
