"""An example of extending mjadapt without editing it: one optimiser plug-in
(:class:`~mjadapt_example.shooting.RandomShooting`, registered as the entry point
``random-shooting``) and hand-written policies for ``--policy``
(:mod:`mjadapt_example.policies`)."""
