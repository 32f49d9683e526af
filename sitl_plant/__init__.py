"""sitl_plant package."""
