"""The net room: Zenoh sessions and patterns, key expressions, security (login, ACL, TLS).

The only room that imports `zenoh`. Imports the ground floor.
"""
