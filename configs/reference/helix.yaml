# The paper's reference (Section 4): p_r = [r sin(w t), r cos(w t), climb t]
kind: helix
radius: 5.0
omega: 1.0
climb: 1.0
