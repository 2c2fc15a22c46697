"""Capture: robot-free demonstration sources (PICO, grippers, wrist cameras, a simulated
demonstrator).

Sources sit behind one interface (:class:`services.capture.source.Source`) and are built
by name with :func:`services.capture.source.make_source`; nothing heavy is imported here.
"""
