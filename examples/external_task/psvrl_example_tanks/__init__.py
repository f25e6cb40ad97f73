"""An example psvrl task from outside the repository (see ``psvrl_example_tanks.two_tanks``)."""
