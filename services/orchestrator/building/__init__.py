"""A building's own commands' core: the accelerated demo (virtual building, gateway, EMS)
and the zone design loads."""
