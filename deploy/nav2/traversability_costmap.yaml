# Nav2 costmap params: travmap's traversability grid as a graded StaticLayer.
#
# Merge into your Nav2 params file (or pass it as a second params file). The
# grid arrives over rmw_zenoh from `travmap serve --ros2` (no ROS on the
# travmap side):
#   /traversability          nav_msgs/OccupancyGrid, TRANSIENT_LOCAL depth 1,
#                            the full grid at 1 Hz (--ros-full-hz) and to every
#                            new subscriber at once;
#   /traversability_updates  map_msgs/OccupancyGridUpdate, each changed window
#                            as the map changes (LiDAR rate).
#
# Values (-1 unknown, 0 free .. 100 lethal: O_trav, METHOD.md eq. 15) become
# Nav2 costs in StaticLayer::interpretValue:
#   -1 (read as 255 = unknown_cost_value)  -> 255 NO_INFORMATION (track_unknown_space)
#   >= lethal_cost_threshold (100)         -> 254 LETHAL_OBSTACLE
#   0..99, with trinary_costmap: false     -> floor(value / 100 * 254)
#                                             (50 -> 127, 99 -> 251)
# With Nav2's default trinary_costmap: true every value below 100 is FREE and
# the grading is lost: keep it false.
global_costmap:
  global_costmap:
    ros__parameters:
      global_frame: map                  # travmap's world frame ([grid] frame)
      robot_base_frame: base_link
      resolution: 0.25                   # = [grid] resolution: no resampling
      track_unknown_space: true          # keep -1 as "no information", not free
      # These four are costmap-level parameters: StaticLayer reads them from
      # the costmap node, not from under its own name.
      trinary_costmap: false             # keep the graded cost (the point of travmap)
      lethal_cost_threshold: 100         # only O_trav = 100 (T <= 0) is lethal
      unknown_cost_value: 255            # -1 read as int8 -> 255
      use_maximum: false
      plugins: ["traversability_layer", "inflation_layer"]
      traversability_layer:
        plugin: "nav2_costmap_2d::StaticLayer"
        enabled: true
        map_topic: /traversability            # travmap serve --ros2 --ros-topic
        map_subscribe_transient_local: true   # get the latest grid on (re)start
        subscribe_to_updates: true            # /traversability_updates windows
        footprint_clearing_enabled: false     # the map knows better than the footprint
      inflation_layer:
        plugin: "nav2_costmap_2d::InflationLayer"
        inflation_radius: 0.55
        cost_scaling_factor: 3.0
