"""Control design: pole placement, LMI design, the stability certificate, simulation."""
