# @package tracking
enabled: true       # write run.rrd (rerun recording) and the PNG figure
rrd: run.rrd
figure: satisfaction.png
