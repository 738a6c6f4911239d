from glob import glob

from setuptools import find_packages, setup

package_name = 'couch_kinematics'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test']),
    package_data={package_name: ['geometry/*.yaml', 'py.typed']},  # py.typed: typed
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
        ('share/' + package_name + '/geometry', glob('couch_kinematics/geometry/*.yaml')),
    ],
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='couch developers',
    maintainer_email='couch@example.org',
    description=(
        'Kinematics of three radiotherapy couch designs (tilt-and-roll table, Protura-type '
        'hexapod, serial PPS), with limits, error model and calibration. Pure numpy/scipy.'
    ),
    license='Apache-2.0',
    tests_require=['pytest'],
    entry_points={
        'console_scripts': [
            'couch_correct = couch_kinematics.cli:main',
        ],
    },
)
