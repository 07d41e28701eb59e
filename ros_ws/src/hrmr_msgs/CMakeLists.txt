cmake_minimum_required(VERSION 3.8)
project(hrmr_msgs)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(std_msgs REQUIRED)

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/Auth.msg"
  "msg/RobotState.msg"
  "msg/ObstacleState.msg"
  "msg/Observation.msg"
  "msg/CommMessage.msg"
  "msg/RobotCommand.msg"
  "msg/WorldState.msg"
  "msg/Transition.msg"
  "msg/PolicyUpdate.msg"
  "msg/EpisodeResult.msg"
  DEPENDENCIES std_msgs
)

ament_export_dependencies(rosidl_default_runtime)
ament_package()
