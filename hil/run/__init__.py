"""The bench as separate processes: ``hil run`` (supervisor, plant, controller, recorder over Zenoh)."""
