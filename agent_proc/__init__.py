"""agent_proc package."""
