"""Fixed benchmark suites on generated worlds (DESIGN.md section 7, ``agv bench nav``).

``nav``: the navigation suite (families x difficulty, static and with movers, seeds from the
reserved benchmark range only) and its in-process lockstep runner. Training refuses every world
these suites use (services/sim/procgen.py ``check_training_world``).
"""
