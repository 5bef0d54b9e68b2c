"""The three-tank plant as an FMI 2.0 FMU (C source and its build)."""
