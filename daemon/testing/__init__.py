"""Hardware-in-the-loop tests of a lab's own: the pytest plugin (entry point ``tankd``), the
harness that starts the daemon against a plant, and the report of a run.
"""
