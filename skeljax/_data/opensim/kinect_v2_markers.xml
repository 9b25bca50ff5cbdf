<?xml version="1.0" encoding="UTF-8"?>
<OpenSimDocument Version="40000">
  <MarkerSet name="kinect_v2_markers">
    <objects>
      <Marker name="SpineBase">
        <socket_parent_frame>/bodyset/pelvis</socket_parent_frame>
        <location>0 0 0</location>
        <fixed>false</fixed>
      </Marker>
      <Marker name="SpineMid">
        <socket_parent_frame>/bodyset/torso</socket_parent_frame>
        <location>0 0.28 0</location>
        <fixed>false</fixed>
      </Marker>
      <Marker name="SpineShoulder">
        <socket_parent_frame>/bodyset/torso</socket_parent_frame>
        <location>0 0.48 0</location>
        <fixed>false</fixed>
      </Marker>
      <Marker name="Neck">
        <socket_parent_frame>/bodyset/head</socket_parent_frame>
        <location>0 0.07 0</location>
        <fixed>false</fixed>
      </Marker>
      <Marker name="Head">
        <socket_parent_frame>/bodyset/head</socket_parent_frame>
        <location>0 0.22 0</location>
        <fixed>false</fixed>
      </Marker>
      <Marker name="HipRight">
        <socket_parent_frame>/bodyset/pelvis</socket_parent_frame>
        <location>0 -0.06 0.08</location>
        <fixed>false</fixed>
      </Marker>
      <Marker name="KneeRight">
        <socket_parent_frame>/bodyset/femur_r</socket_parent_frame>
        <location>0 -0.4 0</location>
        <fixed>false</fixed>
      </Marker>
      <Marker name="AnkleRight">
        <socket_parent_frame>/bodyset/tibia_r</socket_parent_frame>
        <location>0 -0.38 0</location>
        <fixed>false</fixed>
      </Marker>
      <Marker name="FootRight">
        <socket_parent_frame>/bodyset/foot_r</socket_parent_frame>
        <location>0.12 -0.05 0</location>
        <fixed>false</fixed>
      </Marker>
      <Marker name="ShoulderRight">
        <socket_parent_frame>/bodyset/torso</socket_parent_frame>
        <location>0 0.43 0.17</location>
        <fixed>false</fixed>
      </Marker>
      <Marker name="ElbowRight">
        <socket_parent_frame>/bodyset/humerus_r</socket_parent_frame>
        <location>0 -0.27 0</location>
        <fixed>false</fixed>
      </Marker>
      <Marker name="WristRight">
        <socket_parent_frame>/bodyset/ulna_r</socket_parent_frame>
        <location>0 -0.24 0</location>
        <fixed>false</fixed>
      </Marker>
      <Marker name="HandRight">
        <socket_parent_frame>/bodyset/hand_r</socket_parent_frame>
        <location>0 -0.08 0</location>
        <fixed>false</fixed>
      </Marker>
      <Marker name="HipLeft">
        <socket_parent_frame>/bodyset/pelvis</socket_parent_frame>
        <location>0 -0.06 -0.08</location>
        <fixed>false</fixed>
      </Marker>
      <Marker name="KneeLeft">
        <socket_parent_frame>/bodyset/femur_l</socket_parent_frame>
        <location>0 -0.4 0</location>
        <fixed>false</fixed>
      </Marker>
      <Marker name="AnkleLeft">
        <socket_parent_frame>/bodyset/tibia_l</socket_parent_frame>
        <location>0 -0.38 0</location>
        <fixed>false</fixed>
      </Marker>
      <Marker name="FootLeft">
        <socket_parent_frame>/bodyset/foot_l</socket_parent_frame>
        <location>0.12 -0.05 0</location>
        <fixed>false</fixed>
      </Marker>
      <Marker name="ShoulderLeft">
        <socket_parent_frame>/bodyset/torso</socket_parent_frame>
        <location>0 0.43 -0.17</location>
        <fixed>false</fixed>
      </Marker>
      <Marker name="ElbowLeft">
        <socket_parent_frame>/bodyset/humerus_l</socket_parent_frame>
        <location>0 -0.27 0</location>
        <fixed>false</fixed>
      </Marker>
      <Marker name="WristLeft">
        <socket_parent_frame>/bodyset/ulna_l</socket_parent_frame>
        <location>0 -0.24 0</location>
        <fixed>false</fixed>
      </Marker>
      <Marker name="HandLeft">
        <socket_parent_frame>/bodyset/hand_l</socket_parent_frame>
        <location>0 -0.08 0</location>
        <fixed>false</fixed>
      </Marker>
    </objects>
    <groups/>
  </MarkerSet>
</OpenSimDocument>
