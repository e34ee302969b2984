"""The simulation: the one Diagram of Fig. 2 (`diagram`), the scenarios it is
built from (`scenarios`), the recorder of its series (`recorder`), the
metrics computed from them (`metrics`), the Meshcat overlays (`overlays`) and
the reader of a saved replay page (`replay_html`)."""
