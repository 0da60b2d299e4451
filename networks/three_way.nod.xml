<?xml version="1.0" encoding="UTF-8"?>
<!-- Single-lane 3-way (T) intersection: centre node C at the origin, arms to the east, south and west. -->
<nodes>
    <node id="C" x="0.0" y="0.0" type="priority"/>
    <node id="E" x="100.0" y="0.0" type="dead_end"/>
    <node id="S" x="0.0" y="-100.0" type="dead_end"/>
    <node id="W" x="-100.0" y="0.0" type="dead_end"/>
</nodes>
