"""The study: its runs in order or on Ray, seeds, metrics and reports over the stored runs,
run comparison and its records."""
