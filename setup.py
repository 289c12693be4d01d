"""ament_python package setup for vbi_twin."""

from glob import glob

from setuptools import find_packages, setup

package_name = 'vbi_twin'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test', 'bench']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
        ('share/' + package_name + '/config', glob('config/*.yaml') + glob('config/*.csv') + glob('config/*.json')),
        ('share/' + package_name + '/launch', glob('launch/*.launch.py')),
        ('share/' + package_name + '/config/modes', glob('config/modes/*')),
        ('share/' + package_name + '/data/lab_beam_synthetic_128hz', glob('data/lab_beam_synthetic_128hz/*')),
    ],
    install_requires=[
        'setuptools',
        'numpy>=1.26',
        'scipy>=1.11',
        'pyyaml>=6',
        'matplotlib>=3.8',
        'rosbags>=0.10',
        'numba>=0.59',
        'tqdm>=4.66',
    ],
    extras_require={
        'ros': ['ros-jazzy-rclpy[fastrtps]', 'ros-jazzy-common-interfaces'],
        'scale': ['dask[distributed]>=2024.1', 'pyarrow>=14'],
        'test': ['pytest>=8', 'pytest-timeout>=2.2', 'ruff>=0.5', 'colcon-common-extensions', 'threadpoolctl>=3'],
        'bench': ['openseespy'],  # benchmark-only (bench/bench_opensees.py); see docs/sweeps.md
    },
    zip_safe=True,
    maintainer='vbi_twin developers',
    maintainer_email='vbi-twin@example.com',
    description='Digital twin of a bridge under moving vehicles (modal FE + PIM), ROS 2 nodes and IMU bag tools.',
    license='Apache-2.0',
    tests_require=['pytest'],
    entry_points={
        'console_scripts': [
            'vbi-twin = vbi_twin.cli:main',
            'bridge_node = vbi_twin.ros.bridge_node:main',
            'vehicle_node = vbi_twin.ros.vehicle_node:main',
            'monitor_node = vbi_twin.ros.monitor_node:main',
            'replay_node = vbi_twin.ros.replay_node:main',
            'estimator_node = vbi_twin.ros.estimator_node:main',
            'live_events_node = vbi_twin.ros.live_events:main',
        ],
    },
)
