<?xml version="1.0" encoding="UTF-8"?>
<ArgoverseVectorMap>
  <node id="0" x="0.0" y="0.0" />
  <node id="1" x="5.0" y="0.5" />
  <node id="2" x="10.0" y="1.0" />
  <node id="3" x="15.0" y="0.0" />
  <node id="4" x="20.0" y="0.5" />
  <node id="5" x="25.0" y="1.0" />
  <node id="6" x="30.0" y="0.0" />
  <node id="7" x="35.0" y="0.5" />
  <node id="8" x="40.0" y="1.0" />
  <way lane_id="100">
    <tag k="has_traffic_control" v="False" />
    <tag k="turn_direction" v="NONE" />
    <tag k="is_intersection" v="True" />
    <tag k="l_neighbor_id" v="101" />
    <tag k="r_neighbor_id" v="None" />
    <nd ref="0" />
    <nd ref="1" />
    <nd ref="2" />
    <tag k="successor" v="101" />
  </way>
  <way lane_id="101">
    <tag k="has_traffic_control" v="False" />
    <tag k="turn_direction" v="LEFT" />
    <tag k="is_intersection" v="True" />
    <tag k="l_neighbor_id" v="102" />
    <tag k="r_neighbor_id" v="None" />
    <nd ref="3" />
    <nd ref="4" />
    <nd ref="5" />
    <tag k="predecessor" v="100" />
    <tag k="successor" v="102" />
  </way>
  <way lane_id="102">
    <tag k="has_traffic_control" v="False" />
    <tag k="turn_direction" v="RIGHT" />
    <tag k="is_intersection" v="True" />
    <tag k="l_neighbor_id" v="100" />
    <tag k="r_neighbor_id" v="None" />
    <nd ref="6" />
    <nd ref="7" />
    <nd ref="8" />
    <tag k="predecessor" v="101" />
  </way>
</ArgoverseVectorMap>
