"""Safety that holds in the world: declared constraints, calibrated world tubes, ``+safe``.

* :mod:`.spec`: the ``[safety]`` table of a task file (constraints, H_s, backup action);
* :mod:`.constraints`: the constraints, checked on points and soundly on ellipsoids;
* :mod:`.tubes`: world reach sets and tubes of mu_NN, conformally calibrated on MuJoCo;
* :mod:`.online`: the online radius (quantile tracking with delayed feedback);
* :mod:`.world`: one episode's world sets, the safety check and ``+safe``'s filter.

The math and the metrics: docs/design.md §3.12 and §2.4; what they can say: docs/truth.md.
Submodules are imported by name (this package imports nothing, so the scenarios can
reach :mod:`.constraints` without a cycle).
"""
