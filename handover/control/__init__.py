"""The NMPC (Sec. III): the OCP's outputs, costs and constraints (7)–(23)
(`ocp_terms`) and the controller system with its RTI and IPOPT solvers
(`nmpc`)."""
