"""What the scripts do: ``scripts/<name>.py`` parses its flags and calls :func:`run` of the module of that name
here (``train``, ``play``, ``evaluate``, ``model_stats``); ``scripts/soak.py`` starts its training the way
``train`` does (:func:`loco_warp.commands.train.start_training`)."""
