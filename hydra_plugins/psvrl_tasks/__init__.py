"""Hydra's search path gains the configs of the psvrl tasks installed from outside psvrl.

Hydra imports every module of the ``hydra_plugins`` namespace package when an app starts and
calls each :class:`~hydra.plugins.search_path_plugin.SearchPathPlugin`'s
``manipulate_search_path`` (Hydra's documented way for a library to add configs). For each
entry point of group ``psvrl.tasks`` (``NAME = "package.module"``) this one appends
``pkg://package.conf``, so that ``task=NAME`` finds ``package/conf/task/NAME.yaml``. Only
psvrl's own apps (config ``psvrl/conf``) are touched: another Hydra app in the same
environment keeps its search path.
"""

from __future__ import annotations

import importlib.util

from hydra.core.config_search_path import ConfigSearchPath
from hydra.plugins.search_path_plugin import SearchPathPlugin


class PsvrlTasksSearchPathPlugin(SearchPathPlugin):
    def manipulate_search_path(self, search_path: ConfigSearchPath) -> None:
        if not any("psvrl" in str(element.path) and "conf" in str(element.path) for element in search_path.get_path()):
            return  # not a psvrl app
        try:
            from psvrl.tasks import config_package, task_entry_points
        except ImportError:  # a psvrl without task packages (another checkout on the path): nothing to add
            return

        for ep in task_entry_points():
            package = config_package(ep)
            try:
                found = importlib.util.find_spec(package) is not None
            except (ImportError, ValueError):
                found = False
            if found:
                search_path.append(provider=f"psvrl-task-{ep.name}", path=f"pkg://{package}")
