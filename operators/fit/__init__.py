"""The numeric wing of the fitting operators (align, refine, smooth): index facts, the camera, the 2D evidence,
noise estimates, temporal penalties, arm kinematics and the solvers. It imports kinematics and schemas, never an
operator, so the operators can share it without importing one another."""
