"""What the ``sero`` command runs beside training: calibrate, report, render, the demo and
the benches. Not imported by the nodes or the learning core (docs/DESIGN.md, "Layers")."""
