"""The Hydra configs of psvrl's entry points (a package, so that Hydra finds them installed: ``pkg://psvrl/conf``)."""
