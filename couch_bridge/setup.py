from setuptools import find_packages, setup

package_name = 'couch_bridge'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
    ],
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='couch developers',
    maintainer_email='couch@example.org',
    description=(
        'Serial protocol, driver and bridge node for radiotherapy couch hardware.'
    ),
    license='Apache-2.0',
    tests_require=['pytest'],
    entry_points={
        'console_scripts': [
            'couch_bridge = couch_bridge.entry:couch_bridge',
        ],
    },
)
