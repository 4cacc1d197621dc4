"""VRHCF cross-source point cloud registration: the method as a plain Python library.

    from vrhcf_core import Registrar, RegistrationConfig
    result = Registrar(RegistrationConfig.preset('fast')).register(source_xyz, target_xyz)

Nothing here imports rclpy or ROS message packages. Public names resolve lazily so that
importing one stage module does not pull in torch or open3d.
"""
from importlib import import_module
import os

__version__ = '0.1.0'

# Bit-reproducible float32 matrix products from MKL (torch's CPU BLAS here): by default MKL picks
# kernels by the operands' memory alignment, so the same descriptors could give similarities
# that differ in the last bit from run to run, and exact ties (flat walls give equal
# descriptors) then broke differently (test/ros/test_features.py failed 1 run in 7; 0 in 14
# with this). Read when MKL first runs; a value the user set is kept.
os.environ.setdefault('MKL_CBWR', 'AUTO,STRICT')

_EXPORTS = {
    'Registrar': 'vrhcf_core.registrar',
    'RegistrationResult': 'vrhcf_core.registrar',
    'RegistrationConfig': 'vrhcf_core.config',
    'InputError': 'vrhcf_core.preprocess',
}

__all__ = sorted(_EXPORTS) + ['__version__']


def __getattr__(name):
    if name in _EXPORTS:
        return getattr(import_module(_EXPORTS[name]), name)
    raise AttributeError(f'module {__name__!r} has no attribute {name!r}')
