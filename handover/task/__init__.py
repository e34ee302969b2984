"""The handover task: the approach path in F_Ht and its reference (IV-A;
`motion_plan`, the `Planner` system in `planner`) and the phases (III-C, IV;
`phase_logic`, the `PhaseSupervisor` system in `supervisor`)."""
