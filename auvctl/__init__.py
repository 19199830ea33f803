"""auvctl: velocity-form LPV-MPC of the Naminow-D AUV.

The data flow of the package follows its modules:
scenario -> vehicle, environment, reference, controller -> simulator -> log -> plots,
metrics, sweep.
"""

__version__ = "0.1.0"
