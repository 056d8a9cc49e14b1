# Nav2 costmap snippet: the travmap traversability grid as a graded StaticLayer.
#
# Merge into your Nav2 params file. travmap's map/traversability occupancy
# layer follows nav_msgs/OccupancyGrid (-1 unknown, 0 free .. 100 lethal;
# O_trav, METHOD.md eq. 15). StaticLayer turns -1 into 255 (no information)
# and >= lethal_cost_threshold into 254 (lethal). With Nav2's default
# trinary_costmap: true every other value becomes FREE and the grading is
# lost; with false a cell costs value / 100 * 254. Note Nav2 reads exactly 99
# as 253 (inscribed), so such cells are kept out of the robot's footprint too.
#
# NEXT ISSUE: travmap does not publish ROS 2 topics yet. A ROS 2 bridge
# (an rmw_zenoh OccupancyGrid publisher on /travmap/traversability, with
# transient_local durability, plus map_msgs/OccupancyGridUpdate on
# /travmap/traversability_updates for the changed window) is the next piece;
# until then this snippet is the contract that bridge has to meet.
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
        map_topic: /travmap/traversability
        map_subscribe_transient_local: true   # get the latest grid on (re)start
        subscribe_to_updates: true            # /travmap/traversability_updates windows
        footprint_clearing_enabled: false     # the map knows better than the footprint
      inflation_layer:
        plugin: "nav2_costmap_2d::InflationLayer"
        inflation_radius: 0.55
        cost_scaling_factor: 3.0
