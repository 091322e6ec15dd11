# Allowed deviation of one joint; 0 = controller default, -1 = unlimited.
string name
float64 position
float64 velocity
float64 acceleration
float64 effort
