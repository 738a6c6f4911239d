from setuptools import find_packages, setup

package_name = 'couch_controller'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test']),
    package_data={package_name: ['py.typed']},  # typed: type checkers read the annotations
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
    ],
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='couch developers',
    maintainer_email='couch@example.org',
    description='Setup-correction and tumour-tracking nodes, motion state machine and safety for radiotherapy couches.',
    license='Apache-2.0',
    tests_require=['pytest'],
    entry_points={
        'console_scripts': [
            'couch_send_setpoint = couch_controller.entry:couch_send_setpoint',
            'couch_controller = couch_controller.entry:couch_controller',
            'couch_send_correction = couch_controller.entry:couch_send_correction',
            'couch_state_relay = couch_controller.entry:couch_state_relay',
        ],
    },
)
