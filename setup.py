"""ament_python packaging for foldpath_ros (pip and colcon both install from here)."""
from glob import glob

from setuptools import find_packages, setup

package_name = 'foldpath_ros'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(include=[package_name, package_name + '.*']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
        ('share/' + package_name + '/configs', glob('configs/*.yaml')),
        ('share/' + package_name + '/models', glob('models/*.safetensors') + glob('models/*.json')
         + glob('models/*.md')),
        ('share/' + package_name + '/msg_docs', glob('msg_docs/*.md')),
    ],
    package_data={package_name: ['py.typed']},
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='foldpath_ros maintainers',
    maintainer_email='maintainers@foldpath-ros.dev',
    description='FoldPath spray-painting path generation served as a ROS 2 node.',
    license='Apache-2.0',
    python_requires='>=3.10',
    entry_points={
        'console_scripts': [
            'planner = foldpath_ros.ros.node:main',
            'foldpath = foldpath_ros.cli:main',
            'demo_cell = foldpath_ros.ros.demo_cell:main',
        ],
    },
)
