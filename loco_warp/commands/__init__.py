"""What the scripts do: ``scripts/<name>.py`` parses its flags and calls :func:`run` of the module of that name
here (``train``, ``play``, ``evaluate``, ``export``, ``soak``, ``bank``, ``model_stats``, ``benchmark``)."""
