"""One SiL run: what a run is (`scenarios`: scenario, period, run spec), the loop over a stack's
services (`runner`), the identified model it may use and the identification itself."""
