"""MCAP logs: the recorder that writes them, their schema, and the readers behind
``tankd replay`` (metrics, plots, CSV, bit-exact verification).
"""
