"""Code that more than one resEMS service imports: schemas, settings, the building model, clients."""
