<?xml version="1.0"?>
<package format="2">
  <!-- Lets Drake's parser resolve package://handover/... URLs to this folder. -->
  <name>handover</name>
  <version>0.1.0</version>
  <description>Models of the aerial handover: robots, the human coworker, ArUco markers.</description>
  <maintainer email="handover@example.org">handover developers</maintainer>
  <license>BSD-3-Clause</license>
</package>
