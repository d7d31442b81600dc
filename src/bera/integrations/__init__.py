"""Bera in other robot stacks. :mod:`bera.integrations.lerobot`: a LeRobot processor step and a
fail-closed ``select_action`` wrapper (the ``lerobot`` extra; lerobot itself installed with
``--no-deps``)."""
