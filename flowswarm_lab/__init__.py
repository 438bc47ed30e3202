"""flowswarm's laboratory: what runs and judges the vehicle software, never on a vehicle.

- :mod:`flowswarm_lab.launcher`: ``flowswarm up``, the simulator plus one companion process per
  vehicle, progress, results and figures;
- :mod:`flowswarm_lab.demo`: the paper's cases as in-process batch runs;
- :mod:`flowswarm_lab.campaign`: the Monte-Carlo campaign of the avoidance laws;
- :mod:`flowswarm_lab.metrics`: the run metrics every one of them reports;
- :mod:`flowswarm_lab.bench`, :mod:`flowswarm_lab.report`: ``make bench``, ``make report``.

Dependencies run one way: the laboratory imports the simulator (:mod:`sim_bridge`) and the vehicle
runtime (:mod:`companion`); the simulator imports the vehicle's guidance core and wire format;
the vehicle runtime imports neither (``tests/test_architecture.py``).
"""
