from setuptools import find_packages, setup

package_name = 'couch_interfaces'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test']),
    # py.typed: type checkers read the annotations; the Fast DDS profile: see environment.py.
    package_data={package_name: ['py.typed', 'fastdds_profile.xml', 'fastdds_drive_profile.xml']},
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
    ],
    install_requires=['setuptools'],
    zip_safe=False,  # environment.py hands Fast DDS the profile's path on disk
    maintainer='couch developers',
    maintainer_email='couch@example.org',
    description=(
        'Contract of the couch suite: topic, service and frame names, QoS profiles, joint names '
        'per couch model, and validated conversions to standard messages.'
    ),
    license='Apache-2.0',
    tests_require=['pytest'],
    entry_points={
        'console_scripts': [
        ],
    },
)
