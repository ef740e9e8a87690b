"""Losses, optimiser, schedules and the trainer (``invrender fit``)."""
