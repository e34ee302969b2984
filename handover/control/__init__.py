"""The NMPC (Sec. III): the OCP's outputs, costs and constraints (7)–(23)
(`ocp_terms`), its weights per phase and configuration (`weights`), the OCP
over a horizon (`ocp`), its solvers, the real-time iteration (`rti`) and
IPOPT (`ipopt`), and the controller system (`nmpc`)."""
