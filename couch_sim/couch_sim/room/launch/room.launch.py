"""The treatment room for a full ROS 2 Jazzy install: ``ros2 launch couch_sim room.launch.py``.

A thin mirror of ``couch_room`` (which is what runs where there is no ``ros2 launch``): the
same nodes, the same parameter file (``share/couch_sim/config/room.yaml``), the same
choices as launch arguments: ``model`` (tilt_roll, hexapod, pps), ``hardware`` (plant or
bridge; with bridge, start ``couch_mock_device --port-link /tmp/couch_tty`` first, or set
``port`` to a real device), ``record`` (a bag folder, empty for none).
"""

from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.conditions import IfCondition, LaunchConfigurationEquals
from launch.substitutions import LaunchConfiguration, PathJoinSubstitution, PythonExpression
from launch_ros.actions import Node
from launch_ros.substitutions import FindPackageShare


def generate_launch_description() -> LaunchDescription:
    params = PathJoinSubstitution([FindPackageShare('couch_sim'), 'config', 'room.yaml'])
    model = LaunchConfiguration('model')
    record = LaunchConfiguration('record')
    return LaunchDescription([
        DeclareLaunchArgument('model', default_value='hexapod'),
        DeclareLaunchArgument('hardware', default_value='plant'),
        DeclareLaunchArgument('port', default_value='/tmp/couch_tty'),
        DeclareLaunchArgument('record', default_value=''),
        Node(package='couch_sim', executable='couch_record', name='couch_record',
             parameters=[params, {'output': record}],
             condition=IfCondition(PythonExpression(["'", record, "' != ''"]))),
        Node(package='couch_sim', executable='couch_plant', name='couch_plant',
             parameters=[params, {'model': model}],
             condition=LaunchConfigurationEquals('hardware', 'plant')),
        Node(package='couch_bridge', executable='couch_bridge', name='couch_bridge',
             parameters=[params, {'model': model, 'port': LaunchConfiguration('port')}],
             condition=LaunchConfigurationEquals('hardware', 'bridge')),
        Node(package='couch_controller', executable='couch_controller', name='couch_controller',
             parameters=[params, {'model': model}]),
        Node(package='couch_sim', executable='couch_imaging', name='couch_imaging',
             parameters=[params]),
    ])
