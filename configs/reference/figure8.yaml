kind: figure8
ax: 3.0
ay: 3.0
omega: 0.5
height: 1.0
