<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>structpose_ros</name>
  <version>0.1.0</version>
  <description>
    Direct camera relocalisation from one RGB image: scene coordinates and depth regressed by a
    ResNet-34, a weighting CNN and a differentiable weighted Kabsch step give the global camera
    pose in one forward pass (Blanton, Workman, Jacobs: "A Structure-Aware Method for Direct
    Pose Estimation").
  </description>
  <maintainer email="structpose@example.com">structpose_ros developers</maintainer>
  <license>Apache-2.0</license>

  <!-- ROS packages the code imports (test/test_package_xml.py keeps this list in line) and
       the message packages their messages are built of. -->
  <exec_depend>rclpy</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>lifecycle_msgs</exec_depend>
  <exec_depend>nav_msgs</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <!-- Python libraries; mcap, mcap-ros2-support and rosbags have no rosdep key and come
       from pip (setup.py install_requires). -->
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-opencv</exec_depend>
  <exec_depend>python3-torch</exec_depend>
  <exec_depend>python3-torchvision</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-tqdm</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
