"""The service process: ``tankd run``, its control socket, live view and metrics, the loop
process it starts and watches, and the settings that configure them.

The package's own import is light: ``tankd status`` and its kin load only
:mod:`daemon.service.client`.
"""
