"""The MAVLink room: autopilot conventions, boot-time and origin estimation, the UDP endpoint,
the vehicle link, and a small codec the SITL plant uses on its fast path.

Knows no Zenoh. Imports the ground floor.
"""
