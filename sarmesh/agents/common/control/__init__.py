"""The internal control block shared by ground and air agents: pure, hardware-free, one algorithm a module.

- :mod:`.pose` — the 2D pose value and angle helpers
- :mod:`.odometry` — wheel-odometry dead reckoning (differential / skid-steer)
- :mod:`.fix_blending` — blending absolute fixes (GPS, markers) into dead reckoning
- :mod:`.boustrophedon` — a lawnmower coverage path inside a polygon or a set of grid cells
- :mod:`.coverage` — how much of an area a path covers with a given sweep width
- :mod:`.grid_astar` — A* over an occupancy grid
- :mod:`.avoidance` — obstacle map, blocked-path check, re-planning around obstacles
- :mod:`.pure_pursuit` — path tracking with speed / turn limits and a goal tolerance
- :mod:`.navigator` — follows a path with pure pursuit, stopping and re-planning around obstacles

Units: metres, radians (CCW positive, ENU mission frame), seconds.
"""
