"""The controller: pure JAX, never imports mujoco (it is what gets exported).

robot.py       Robot geometry; the shared sizes N_WHEELS, N_JOINTS, N_QDOT, N_TWIST
linalg.py      small dense products as multiply-and-sum (the one matrix helper)
kinematics.py  arm FK/Jacobian, base Jacobian + IO-SFL, augmented J_m, pseudo-inverse
fields.py      declared parameter fields (default, shape, unit, range) and validation
admittance.py  AdmittanceParams; intention, mass/damping adaptation, exact integration
tank.py        TankParams; the passivity row and the tank update
barriers.py    BarrierParams; the Rows contract; safety, cylinder and joint-limit rows
problem.py     MotionParams; the whole-body QP (cost W, speed box, stacked rows)
qp.py          the dense QP solver: exact dual active set, implicit gradients
controller.py  Params (the groups composed), Observation, State, Command, Info, step
live.py        Controller: the jitted step with its state, for a user's own loop
pytree.py      static fields and dtype casts shared by the pytrees
"""
