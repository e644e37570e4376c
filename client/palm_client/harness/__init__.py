"""Harnesses that drive robots and simulators through palm_client (sim loop, xArm driver, LIBERO)."""
