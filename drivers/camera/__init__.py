"""Camera drivers: OpenCV ``VideoCapture`` (:mod:`.opencv`, plugin ``camera``) and ROS image
topics over rosbridge (:mod:`.ros`, plugin ``ros_camera``), both publishing ``Frame`` events."""
