"""The field: the robot's side of the task in metres — the live :class:`~gsljax.field.mission.Mission` loop,
the replay of a measurement log (:mod:`.replay`) and a simulated robot among trees (:mod:`.robot`)."""
