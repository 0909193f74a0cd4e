"""The simulated vehicle on real labelled imagery: world, perception, planning map, the
drive loop, seeded courses, and transports to the service (HTTP or in-process)."""
