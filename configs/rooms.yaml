# A building (issue 41): four rooms of random sizes with two doors each (gsljax.physics.obstacles.rooms; every
# room reaches the area's open sides), the scenario's field in its walls, the robot moving in them (a move through
# a wall ends the episode as leaving the grid does) and its inverse model told them (env.map_known; false: the
# map-blind model of the open area). Indoors the drift is weak: max_wind is at most 0.2 with rooms
# (gsljax.physics.scenario.ROOMS_MAX_WIND). The observation gains the floor: five channels (blocked, and each
# move's face closed). Use: python -m gsljax.evaluate --config configs/rooms.yaml --policy greedy
env:
  scenario:
    layout: rooms
    max_wind: 0.2
  map_known: true
