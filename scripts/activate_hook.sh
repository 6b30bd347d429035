# >>> hetero_il_ros: ROS prefix >>>
# Appended to the venv's bin/activate by scripts/setup.sh (the block is replaced on every set-up).
# The venv is a ROS prefix (the ros-jazzy-* wheels and hetero_il_msgs install into it, and
# scripts/ament_prefix.py lays hetero_il_ros out there), and ROS tooling finds packages through
# AMENT_PREFIX_PATH: `ros2 pkg`, `ros2 run` and `ros2 interface` need it. Activating twice adds the
# venv once; deactivate takes it out again and leaves the rest of the path as it was.
case ":${AMENT_PREFIX_PATH-}:" in
    *":$VIRTUAL_ENV:"*) ;;
    *) export AMENT_PREFIX_PATH="$VIRTUAL_ENV${AMENT_PREFIX_PATH:+:$AMENT_PREFIX_PATH}" ;;
esac
eval "_hetero_il_venv_$(declare -f deactivate)"
deactivate () {
    _hetero_il_path=":${AMENT_PREFIX_PATH-}:"
    _hetero_il_path="${_hetero_il_path//":$VIRTUAL_ENV:"/:}"
    _hetero_il_path="${_hetero_il_path#:}"
    _hetero_il_path="${_hetero_il_path%:}"
    if [ -n "$_hetero_il_path" ]; then
        export AMENT_PREFIX_PATH="$_hetero_il_path"
    else
        unset AMENT_PREFIX_PATH
    fi
    unset _hetero_il_path
    _hetero_il_venv_deactivate "$@"
    if [ "${1-}" != "nondestructive" ]; then
        unset -f _hetero_il_venv_deactivate
    fi
}
# <<< hetero_il_ros: ROS prefix <<<
