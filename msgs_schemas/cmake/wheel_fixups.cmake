# Work-arounds for building interfaces against the ROS 2 Jazzy pip wheels.
#
# The wheels' exported *__rosidl_generator_py targets carry include folders of the
# machine the wheels were built on (e.g. /opt/python/cp311-cp311/include/python3.11).
# CMake refuses imported targets with non-existent include paths, so after the
# dependencies are found we drop those paths and add this interpreter's and numpy's.

find_package(Python3 REQUIRED COMPONENTS Interpreter Development.Module)
execute_process(
  COMMAND "${Python3_EXECUTABLE}" -c "import numpy; print(numpy.get_include())"
  OUTPUT_VARIABLE AVO_NUMPY_INCLUDE
  OUTPUT_STRIP_TRAILING_WHITESPACE
  RESULT_VARIABLE _avo_numpy_rc)
if(NOT _avo_numpy_rc EQUAL 0)
  message(FATAL_ERROR
    "avo_msgs: numpy is not importable by ${Python3_EXECUTABLE}; install it first: "
    "'${Python3_EXECUTABLE} -m pip install numpy'")
endif()

macro(avo_fix_imported_include_dirs)
  get_property(_avo_targets DIRECTORY PROPERTY IMPORTED_TARGETS)
  foreach(_tgt IN LISTS _avo_targets)
    get_target_property(_dirs ${_tgt} INTERFACE_INCLUDE_DIRECTORIES)
    if(NOT _dirs)
      continue()
    endif()
    set(_kept "")
    set(_dropped FALSE)
    foreach(_d IN LISTS _dirs)
      if(_d MATCHES "^\\$<" OR EXISTS "${_d}")
        list(APPEND _kept "${_d}")
      else()
        set(_dropped TRUE)
      endif()
    endforeach()
    if(_dropped)
      if(_tgt MATCHES "__rosidl_generator_py$")
        list(APPEND _kept "${Python3_INCLUDE_DIRS}" "${AVO_NUMPY_INCLUDE}")
      endif()
      set_target_properties(${_tgt} PROPERTIES INTERFACE_INCLUDE_DIRECTORIES "${_kept}")
    endif()
  endforeach()
endmacro()
