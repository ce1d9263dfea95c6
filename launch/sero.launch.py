"""The sero_ros stack for one robot: sim_bridge_node, ood_monitor_node and policy_node with
the installed params/<robot>.yaml.

    ros2 launch sero_ros sero.launch.py robot:=hopper
    ros2 launch sero_ros sero.launch.py namespace:=robot1 lockstep:=false
    ros2 launch sero_ros sero.launch.py learner:=remote     # + learner_node; start_learner:=false: not here
"""
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.conditions import IfCondition
from launch.substitutions import AndSubstitution, EqualsSubstitution, LaunchConfiguration
from launch_ros.actions import Node
from launch_ros.parameter_descriptions import ParameterValue
from launch_ros.substitutions import FindPackageShare


def generate_launch_description() -> LaunchDescription:
    robot = LaunchConfiguration("robot")
    namespace = LaunchConfiguration("namespace")
    lockstep = ParameterValue(LaunchConfiguration("lockstep"), value_type=bool)
    # A path as concatenated substitutions: a nested list inside PathJoinSubstitution needs
    # launch >= 3.4.5 (Jazzy's first releases refuse it).
    params = [FindPackageShare("sero_ros"), "/params/", robot, ".yaml"]
    checkpoint = {"checkpoint": LaunchConfiguration("checkpoint")}
    learner = LaunchConfiguration("learner")
    # rclpy's sim time listens on /clock; the simulator of a namespace publishes its own
    # (/robot1/clock): each node of the stack takes its namespace's (the same /clock at the root).
    clock = [("/clock", "clock")]
    return LaunchDescription([
        DeclareLaunchArgument("robot", default_value="half_cheetah",
                              description="the task: half_cheetah, hopper, walker2d or ant"),
        DeclareLaunchArgument("checkpoint", default_value="",
                              description="trained policy ('': the shipped one for the robot)"),
        DeclareLaunchArgument("namespace", default_value="", description="namespace of the whole stack"),
        DeclareLaunchArgument("lockstep", default_value="true",
                              description="true: the simulator steps when a command comes (as fast as the "
                                          "policy allows); false: at the robot's real rate"),
        DeclareLaunchArgument("retraining_enabled", default_value="true",
                              description="policy_node switches to retraining by itself"),
        DeclareLaunchArgument("learner", default_value="local",
                              description="local: policy_node learns in a thread; remote: learner_node does, over DDS"),
        DeclareLaunchArgument("start_learner", default_value="true",
                              description="with learner:=remote, start learner_node here too (false: it runs "
                                          "on another machine of the same ROS domain)"),
        Node(package="sero_ros", executable="sim_bridge_node", namespace=namespace, remappings=clock,
             parameters=[params, {"lockstep": lockstep}]),
        Node(package="sero_ros", executable="ood_monitor_node", namespace=namespace, remappings=clock,
             parameters=[params, checkpoint]),
        Node(package="sero_ros", executable="policy_node", namespace=namespace, remappings=clock,
             parameters=[params, checkpoint, {
                 # the learner sets the pace only where the simulator waits for it
                 "sync_updates": lockstep, "learner": learner,
                 "retraining_enabled": ParameterValue(LaunchConfiguration("retraining_enabled"), value_type=bool)}]),
        Node(package="sero_ros", executable="learner_node", namespace=namespace, remappings=clock,
             parameters=[params, checkpoint, {"sync_updates": lockstep}],
             condition=IfCondition(AndSubstitution(EqualsSubstitution(learner, "remote"),
                                                   LaunchConfiguration("start_learner")))),
    ])
