cmake_minimum_required(VERSION 3.8)
project(hetero_il_msgs)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(std_msgs REQUIRED)
find_package(builtin_interfaces REQUIRED)

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/DemoSample.msg"
  "msg/OptimalityLabel.msg"
  "msg/SampleScore.msg"
  "msg/DemonstrationChunk.msg"
  "msg/IngestReport.msg"
  "msg/IngestSummary.msg"
  "msg/DemonstratorExpertise.msg"
  "msg/FleetExpertise.msg"
  "msg/ScoreChunk.msg"
  "msg/ScorerStatus.msg"
  "msg/AlignmentSample.msg"
  "msg/TrainerProgress.msg"
  "srv/GetAlignmentQuery.srv"
  "srv/SubmitAlignmentVerdict.srv"
  "srv/GetScores.srv"
  DEPENDENCIES std_msgs builtin_interfaces
)

# Workaround for the ROS 2 Jazzy PyPI wheels (ros-jazzy-*): several exported
# *__rosidl_generator_py targets (service_msgs among them, which every .srv depends on) carry the
# wheel build machine's Python include dir (/opt/python/cp311-cp311/include/python3.11) in
# INTERFACE_INCLUDE_DIRECTORIES, and CMake refuses to generate with a non-existent include dir.
# Drop the entries that do not exist. On a normal ROS install every entry exists, so this is a
# no-op there.
get_directory_property(_hetero_il_imported_targets IMPORTED_TARGETS)
foreach(_target IN LISTS _hetero_il_imported_targets)
  get_target_property(_dirs ${_target} INTERFACE_INCLUDE_DIRECTORIES)
  if(NOT _dirs)
    continue()
  endif()
  set(_kept "")
  foreach(_dir IN LISTS _dirs)
    # Keep generator expressions untouched: they are only resolved at generation time.
    if(_dir MATCHES "^\\$<" OR EXISTS "${_dir}")
      list(APPEND _kept "${_dir}")
    endif()
  endforeach()
  if(NOT "${_kept}" STREQUAL "${_dirs}")
    set_target_properties(${_target} PROPERTIES INTERFACE_INCLUDE_DIRECTORIES "${_kept}")
  endif()
endforeach()

ament_export_dependencies(rosidl_default_runtime)
ament_package()
