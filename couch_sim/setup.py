from setuptools import find_packages, setup

package_name = 'couch_sim'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test']),
    package_data={package_name: ['plant/params/*.yaml', 'room/config/*.yaml', 'room/traces/*',
                                'room/launch/*.py']},
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
        ('share/' + package_name + '/launch', ['couch_sim/room/launch/room.launch.py']),
        ('share/' + package_name + '/config', ['couch_sim/room/config/room.yaml']),
    ],
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='couch developers',
    maintainer_email='couch@example.org',
    description=(
        'The simulated treatment room: the couch plant with its internal controller at 1 kHz, '
        'the mock serial device, respiratory-trace replay and recording, offline tracking '
        'evaluation, the room launcher and the demo.'
    ),
    license='Apache-2.0',
    tests_require=['pytest'],
    entry_points={
        'console_scripts': [
            'couch_ideal_plant = couch_sim.entry:couch_ideal_plant',
            'couch_demo = couch_sim.entry:couch_demo',
            'couch_plant = couch_sim.entry:couch_plant',
            'couch_chirp = couch_sim.entry:couch_chirp',
            'couch_fit_plant = couch_sim.entry:couch_fit_plant',
            'couch_record = couch_sim.entry:couch_record',
            'couch_replay = couch_sim.entry:couch_replay',
            'couch_trace_to_bag = couch_sim.entry:couch_trace_to_bag',
            'couch_bag_report = couch_sim.entry:couch_bag_report',
            'couch_imaging = couch_sim.entry:couch_imaging',
            'couch_room = couch_sim.entry:couch_room',
            'couch_fuzz = couch_sim.entry:couch_fuzz',
            'couch_mock_device = couch_sim.entry:couch_mock_device',
            'couch_track = couch_sim.entry:couch_track',
            'couch_study = couch_sim.entry:couch_study',
        ],
    },
)
