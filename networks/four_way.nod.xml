<?xml version="1.0" encoding="UTF-8"?>
<!-- Single-lane 4-way intersection: centre node C at the origin, arm ends 100 m out. -->
<nodes>
    <node id="C" x="0.0" y="0.0" type="priority"/>
    <node id="N" x="0.0" y="100.0" type="dead_end"/>
    <node id="E" x="100.0" y="0.0" type="dead_end"/>
    <node id="S" x="0.0" y="-100.0" type="dead_end"/>
    <node id="W" x="-100.0" y="0.0" type="dead_end"/>
</nodes>
