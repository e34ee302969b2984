"""The simulation: the one Diagram of Fig. 2 (`diagram`), the scenarios it is
built from (`scenarios`), the recorder of its series (`recorder`), the
metrics computed from them (`metrics`) and the Meshcat overlays
(`meshcat_extras`)."""
