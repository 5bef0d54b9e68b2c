"""tankd plug-ins that fail on purpose, one way each (see pyproject.toml)."""
