cmake_minimum_required(VERSION 3.16)
project(avo_msgs)

# Built from the ROS 2 Jazzy pip wheels, wrapped by scikit-build-core (see pyproject.toml).
# The install prefix is the Python environment's root, which is also the ament prefix.
include(cmake/wheel_fixups.cmake)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(std_msgs REQUIRED)
find_package(geometry_msgs REQUIRED)
find_package(trajectory_msgs REQUIRED)

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/ContactMode.msg"
  "msg/TaskState.msg"
  "msg/TaskEvent.msg"
  "msg/Plan.msg"
  "srv/EvaluateValue.srv"
  "srv/ResetSim.srv"
  "srv/InjectFault.srv"
  DEPENDENCIES std_msgs geometry_msgs trajectory_msgs
)

avo_fix_imported_include_dirs()

ament_export_dependencies(rosidl_default_runtime)
ament_package()
